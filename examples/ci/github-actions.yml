# .github/workflows/robustness.yml: the robustness gate on every pull request.
# The baseline is a sweep folder of the same config kept in the repository
# (ci/baseline/, refreshed by hand when a change is meant to move it: docs/guide/ci.md).
name: robustness
on:
  pull_request:
  push:
    branches: [main]

jobs:
  robustness:
    runs-on: ubuntu-latest
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.12"
      - name: Install iblf-jax
        # The tool from where you keep it: a wheel, a git URL, or this checkout (-e .).
        run: pip install "iblf-jax @ git+https://github.com/YOUR-ORG/iblf-jax"
      - name: Sweep, check, compare with the baseline
        run: examples/ci/gate.sh examples/ci/robustness.toml results/ci ci/baseline examples/ci/regression.toml
      - name: Keep the result folder
        if: always()
        uses: actions/upload-artifact@v4
        with:
          name: robustness-results
          path: |
            results/ci
            results/ci-vs-baseline
            results/ci.check.xml
            results/ci.compare.xml
      - name: Show the expectations as test results
        if: always()
        uses: mikepenz/action-junit-report@v4
        with:
          report_paths: "results/ci.*.xml"
