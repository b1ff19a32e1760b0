site_name: pvrnn
site_description: PV-RNN and the sensory-attenuation experiment of Idei et al. (Scientific Reports 2022), in JAX
docs_dir: docs
exclude_docs: |
  _hooks/
theme:
  name: material
  # no Google Fonts: every page reads offline with the system's fonts
  font: false
  features:
    - content.code.copy
    - navigation.sections
    - navigation.top
    - search.highlight
  palette:
    - scheme: default
      toggle:
        icon: material/weather-night
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/weather-sunny
        name: Light mode
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
hooks:
  - docs/_hooks/offline_math.py
nav:
  - Home: index.md
  - Getting started: getting-started.ipynb
  - The model: model.md
  - Semantics and switches: semantics.md
  - Sweeps: sweeps.md
  - Reliability: reliability.md
  - Speed: speed.md
  - Examples:
      - "A new modality: interoception": examples.md
  - Results:
      - "Every result beside the paper": results.md
      - "Published recordings, fast profile": results/fast-published/README.md
      - "Its report": results/fast-published/report.md
      - "Published recordings, paper's scale": results/paper-published/README.md
      - "Its report (paper's scale)": results/paper-published/report.md
      - "The authors' network, three weightings": results/published-network/README.md
      - "Supplement (Fig. S4–S9), fast profile": results/supplement/README.md
      - "Its sweep report": results/supplement/sweep_report.md
      - "Its settings' reports":
          - "baseline": results/supplement/baseline/report.md
          - "executive_z0": results/supplement/executive_z0/report.md
          - "single_timescale": results/supplement/single_timescale/report.md
          - "sensory_w0.001": results/supplement/sensory_w0.001/report.md
          - "sensory_w0.025": results/supplement/sensory_w0.025/report.md
          - "association_w0.001": results/supplement/association_w0.001/report.md
          - "association_w0.025": results/supplement/association_w0.025/report.md
          - "executive_w0.001": results/supplement/executive_w0.001/report.md
          - "executive_w0.025": results/supplement/executive_w0.025/report.md
          - "units10": results/supplement/units10/report.md
          - "units20": results/supplement/units20/report.md
          - "association_z1": results/supplement/association_z1/report.md
          - "association_z2": results/supplement/association_z2/report.md
          - "association_z4": results/supplement/association_z4/report.md
          - "association_z5": results/supplement/association_z5/report.md
  - Getting the data: data.md
  - API reference:
      - api.md
      - config: api/config.md
      - model: api/model.md
      - recurrence: api/recurrence.md
      - parallel: api/parallel.md
      - free_energy: api/free_energy.md
      - step_terms: api/step_terms.md
      - ensemble: api/ensemble.md
      - learning: api/learning.md
      - training: api/training.md
      - history: api/history.md
      - checkpoint: api/checkpoint.md
      - environment: api/environment.md
      - arm: api/arm.md
      - arm_data: api/arm_data.md
      - inference: api/inference.md
      - window_inference: api/window_inference.md
      - closed_loop: api/closed_loop.md
      - results: api/results.md
      - data: api/data.md
      - analysis: api/analysis.md
      - figures: api/figures.md
      - summary: api/summary.md
      - paper: api/paper.md
      - report: api/report.md
      - report_page: api/report_page.md
      - experiment: api/experiment.md
      - pipeline: api/pipeline.md
      - files: api/files.md
      - importer: api/importer.md
      - sweep: api/sweep.md
      - errors: api/errors.md
      - runlock: api/runlock.md
plugins:
  - search
  - mkdocs-jupyter:
      execute: true
      include: ["*.ipynb"]
      # the notebook's own first heading is its title
      ignore_h1_titles: false
      include_source: true
      allow_errors: false
      # executed at every build: a cached output could hide a change of pvrnn itself
      cache: false
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          inventories: []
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
            heading_level: 1
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            scoped_crossrefs: true
            relative_crossrefs: true
            show_symbol_type_heading: true
            summary: true
markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true
  # the examples page shows the example's files as they are
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
extra_css:
  - stylesheets/extra.css
extra_javascript:
  - javascripts/mathjax-config.js
  - assets/mathjax/MathJax.js?config=TeX-AMS-MML_HTMLorMML-full
