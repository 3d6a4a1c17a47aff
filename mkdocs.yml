site_name: coadapt
site_description: Collaborative Adaptation for resilient cooperative multi-agent RL, in JAX
repo_name: coadapt
docs_dir: docs
site_dir: build/site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
  palette:
    - scheme: default
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            show_source: false
            show_root_heading: true
            members_order: source
            docstring_style: sphinx
            show_signature_annotations: true
nav:
  - Home: index.md
  - Guide:
      - The environment: environment.md
      - Configuration: configuration.md
      - Adaptation (relations, trigger): adaptation.md
      - Reproducing the paper: reproduce.md
      - Sweeps: sweeps.md
      - Live tracking: tracking.md
      - Interop (EPyMARL, JaxMARL, PettingZoo): interop.md
      - Extending coadapt: extending.md
  - Results:
      - Results, run by run: results.md
      - Learners that keep what they learn: stability.md
      - Performance: performance.md
  - Development:
      - Architecture: architecture.md
  - API reference: api.md
