"""The main job at 4 million samples on a Slurm cluster, with dask-jobqueue.

dask-jobqueue is not a dependency: `pip install dask-jobqueue` on the client (a login
node, in tmux). The result folder must be on a filesystem every worker sees.
`cluster()` needs Slurm; tests/test_docs.py checks the call `sweep` makes.
"""

from __future__ import annotations


# --8<-- [start:cluster]
def cluster():
    from dask_jobqueue import SLURMCluster

    slurm = SLURMCluster(
        queue="compute",
        account="myproject",
        walltime="04:00:00",
        cores=16,
        processes=16,  # 16 single-threaded workers per job
        memory="32GB",
        job_script_prologue=[
            "source /shared/venvs/iblf/bin/activate",
            "export IBLF_CPU_DEVICES=1 XLA_FLAGS=--xla_force_host_platform_device_count=1",
        ],
    )
    slurm.scale(jobs=8)  # 128 workers
    return slurm


def sweep(scheduler, out="/shared/results/case1_4m", sets=("sweep.samples=4194304",)):
    import iblf_jax
    from iblf_jax.config import load_config
    from iblf_jax.sweep.runner import run_sweep

    iblf_jax.setup()
    cfg = load_config("configs/case1_robustness.toml", list(sets))
    return run_sweep(cfg, out, scheduler=scheduler)


# --8<-- [end:cluster]
def main():
    return sweep(cluster().scheduler_address)


if __name__ == "__main__":
    main()
