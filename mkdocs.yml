# The documentation site: `.venv/bin/mkdocs build --strict -d /tmp/iblf-site` (or
# `mkdocs serve`). Install with `pip install -e '.[docs]'`. tests/test_docs.py builds it.
site_name: iblf-jax
site_description: IBLF backstepping neural control with state and input constraints, and batched Monte-Carlo robustness studies in JAX
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]  # the repository root: pages include examples/*.py
      check_paths: true  # a missing example fails the build

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            # The package's docstrings are prose with backticks; the few sections they
            # have follow the Google style.
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            separate_signature: true
            heading_level: 3
            members_order: source

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - Configs: guide/configs.md
      - Reading results: guide/results.md
      - Result folders: guide/result-folders.md
      - Running on a cluster: guide/cluster.md
      - Worst-case search: guide/search.md
      - How likely is failure: guide/probability.md
      - Sensitivity: guide/sensitivity.md
      - The step-size audit: guide/audit.md
      - Baseline controllers: guide/baselines.md
      - Your own plant and controller: guide/own-plant.md
      - Performance and benchmarks: guide/performance.md
      - Robustness in CI: guide/ci.md
  - Studies:
      - studies/index.md
      - The main job: studies/main-job.md
      - Initial states: studies/initial-states.md
      - Case 2: studies/case2.md
      - Sensitivity of the main job: studies/sensitivity.md
      - Step size of the main job: studies/step-size.md
      - Baselines: studies/baselines.md
      - Falsification: studies/falsification.md
      - Worst case of the main box: studies/worst-case.md
      - How likely is failure: studies/probability.md
      - The paper's claims: studies/claims.md
      - Performance: studies/performance.md
  - API reference:
      - api/index.md
      - Commands: api/commands.md
      - Configs: api/config.md
      - Plants, networks, controllers: api/plant.md
      - Search methods: api/search.md
  - Design:
      - The design as implemented: design.md
      - Baseline controllers: baselines.md
