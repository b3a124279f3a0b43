site_name: smctrack
site_description: Robust path tracking of wheeled mobile robots with sliding-mode control
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Model and errata: model.md
  - Scenario file format: scenario-format.md
  - Realism pack: realism.md
  - MuJoCo plant: mujoco.md
  - Identifying your robot: identify.md
  - Results: results.md
  - Gymnasium environment: gym.md
  - Tuning: tuning.md
  - Outputs and safety: outputs.md
  - API reference:
      - Overview: api/index.md
      - Simulation: api/simulation.md
      - Parameters: api/parameters.md
      - Paths: api/paths.md
      - Scenarios and studies: api/scenarios.md
      - Results and metrics: api/results.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            separate_signature: true
            show_signature_annotations: true
            filters: ["!^_"]
            heading_level: 2
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
