site_name: ccmbrl
site_description: Controllability-constrained model-based RL on Gymnasium and Stable-Baselines3
docs_dir: docs
site_dir: site
theme:
  name: mkdocs
strict: true
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
  - admonition
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Concepts: concepts.md
  - Architecture: architecture.md
  - User guide:
      - Environments: environments.md
      - Datasets: datasets.md
      - World models: world-models.md
      - The regulariser: regulariser.md
      - Training: training.md
      - Planners: planners.md
      - The MPC agent: agent.md
      - Comparison with SB3: comparison.md
      - Custom envs and models: custom-envs.md
      - Reliability and security: reliability.md
  - Why models fail to control: why-control.md
  - Results: results.md
  - API reference: api.md
  - Contributing:
      - Internal contract: contributing/internal-contract.md
