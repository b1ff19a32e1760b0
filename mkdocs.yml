site_name: pvrnn
site_description: PV-RNN and the sensory-attenuation experiment of Idei et al. (Scientific Reports 2022), in JAX
docs_dir: docs
theme:
  name: readthedocs
  highlightjs: false
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - The model: model.md
  - Semantics and switches: semantics.md
  - Sweeps: sweeps.md
  - Reliability: reliability.md
  - Results:
      - "Published recordings, fast profile": results/fast-published/README.md
      - "Its report": results/fast-published/report.md
  - API reference: api.md
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
markdown_extensions:
  - admonition
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
extra_javascript:
  - javascripts/mathjax-config.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js
