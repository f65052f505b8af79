site_name: jaxdrn
site_description: Identify the dynamics of an industrial robot with Digital Recurrent Networks, in JAX.
# `mkdocs build --strict` (CI) turns every warning into an error: broken links, pages missing from
# the nav, and griffe's docstring warnings.
strict: true
# The built site goes to site/ (ignored by git); CI builds into a temporary folder.
site_dir: site
# Broken anchors are warnings too (so errors under --strict); mkdocs' default only logs them.
validation:
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: Light mode

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            # The docstrings are written in Equinox's dialect (`**Arguments:**`, a blank line,
            # bullets; `**Returns:**`; `**Attributes:**`), which is plain Markdown. No griffe
            # docstring style, so griffe parses no sections and emits no section warnings; the
            # text is rendered as Markdown as written.
            docstring_style: null
            show_root_heading: true
            show_root_full_path: true
            show_root_toc_entry: true
            show_source: false
            show_bases: false
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: false
            members_order: source
            heading_level: 2
            # Equinox modules: document the constructor and __call__, not every field.
            merge_init_into_class: true
            filters: ["!^_"]

nav:
  - Getting started: index.md
  - The paper:
      - Reproducing the paper: reproducing.md
      - Reproduction results: reproduce-results.md
      - Reading the paper: reading-the-paper.md
  - User guide:
      - The plant: plant.md
      - Models and training: models-and-training.md
      - The training engine: training-engine.md
      - Identify your own system: identify.md
      - Grey-box identification: grey-box.md
      - Online identification: online.md
      - Reliability: reliability.md
      - Faults and guarantees: reliability-faults.md
      - Running bigger: running-bigger.md
  - Benchmarks: benchmarks.md
  - Development: development.md
  - API reference:
      - api/index.md
      - Plant: api/plant.md
      - Experiments and signals: api/experiments.md
      - Model and derivatives: api/model.md
      - Training: api/training.md
      - Persistence: api/persistence.md
      - Metrics: api/metrics.md
      - Identification: api/identification.md
      - Grey-box identification: api/grey-box.md
