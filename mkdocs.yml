site_name: SAC-CLF lab
site_description: Soft Actor-Critic through a control-Lyapunov-function QP safety filter, with a live dashboard
docs_dir: docs
site_dir: site
use_directory_urls: false

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: indigo

exclude_docs: |
  _hooks/
  results/**/summaries/

hooks:
  - docs/_hooks/hooks.py

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            extensions:
              - docs/_hooks/griffe_rst.py:RstRoles
            docstring_style: google
            show_source: true
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
            heading_level: 2

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The dashboard: dashboard.md
  - Docker demo: docker.md
  - "Tutorial: your own plant": tutorial-own-plant.md
  - The safety filter, explained: safety-filter.md
  - Training: training.md
  - Studies and results:
      - How to reproduce them: studies.md
      - The results page: RESULTS.md
      - "Table: CLF design": results/paper5/clf-design/clf-design_table.md
      - "Table: adaptive constraints": results/paper5/adaptive/adaptive_table.md
      - "Table: vibration dampening": results/paper5/smoothing/smoothing_table.md
      - "Table: safety": results/paper5/safety/safety_table.md
      - "Investigation: learning through the filter": investigations/sacclf_learning.md
  - Sweeps beyond one machine: sweeps.md
  - Measurements:
      - "Safe on the real plant: the learned mismatch model": benchmarks/results/mismatch.md
      - Filter solvers: benchmarks/results/filter.md
      - Sampled vs continuous condition: benchmarks/results/sampled.md
      - "Where the CLF holds: the certified region": benchmarks/results/certify.md
      - "Input limits: the polytope solver": benchmarks/results/polytope.md
      - Training speed: benchmarks/results/train.md
      - "A gradient step: SB3's and the fused update": benchmarks/results/train_update.md
      - "A whole run against stock stable-baselines3": benchmarks/results/run_time.md
      - Training defaults: benchmarks/results/train_defaults.md
      - Time to quality: benchmarks/results/time_to_quality.md
      - Several environments: benchmarks/results/train_vec.md
      - Evaluation: benchmarks/results/eval.md
      - "Start-up: to the first training step": benchmarks/results/startup.md
      - Learning through the filter: benchmarks/results/learning.md
      - "Learning: NCT at 5,000 steps": benchmarks/results/learning_nct5k.md
      - Dashboard overhead: benchmarks/results/dashboard.md
      - Dashboard load and soak: benchmarks/results/load.md
      - Sweeps, local vs Ray: benchmarks/results/sweep.md
      - The re-cut, before and after: benchmarks/results/recut.md
  - Reference:
      - Configuration: configuration.md
      - Command line: cli.md
      - API: api.md
  - Architecture: ARCHITECTURE.md
  - Design notes: design-notes.md
  - Reliability and security: reliability.md
  - Troubleshooting: troubleshooting.md
