# .gitlab-ci.yml: the robustness gate on every merge request and on main.
# The baseline is a sweep folder of the same config kept in the repository
# (ci/baseline/, refreshed by hand when a change is meant to move it: docs/guide/ci.md).
robustness:
  image: python:3.12
  script:
    # The tool from where you keep it: a wheel, a git URL, or this checkout (-e .).
    - pip install "iblf-jax @ git+https://gitlab.com/YOUR-GROUP/iblf-jax"
    - examples/ci/gate.sh examples/ci/robustness.toml results/ci ci/baseline examples/ci/regression.toml
  artifacts:
    when: always
    paths:
      - results/ci
      - results/ci-vs-baseline
    reports:
      junit:
        - results/ci.check.xml
        - results/ci.compare.xml
  rules:
    - if: $CI_PIPELINE_SOURCE == "merge_request_event"
    - if: $CI_COMMIT_BRANCH == $CI_DEFAULT_BRANCH
