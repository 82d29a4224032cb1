site_name: starbench
site_description: A physically based star-sensor image simulator and evaluation bench
repo_name: starbench
docs_dir: docs
site_dir: site
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
exclude_docs: |
  *.py
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
hooks:
  - docs/_hooks.py
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [build/docs-src]
          options:
            docstring_style: numpy
            extensions:
              - docs/_griffe_lazy.py:LazyExports
              - docs/_griffe_docstrings.py:SphinxRoles
              - docs/_griffe_docstrings.py:CommentDocs
            show_submodules: false
            show_root_heading: false
            show_root_toc_entry: false
            show_source: false
            show_if_no_docstring: true
            members_order: alphabetical
            heading_level: 2
            separate_signature: true
            show_signature_annotations: true
            merge_init_into_class: true
            docstring_section_style: table
nav:
  - Home: index.md
  - Measured numbers: measurements.md
  - Star identification: identification.md
  - Rolling shutter: rolling-shutter.md
  - Optics: optics.md
  - The catalogue: catalogue.md
  - The command line: cli.md
  - Conventions: conventions.md
  - Paper deviations: paper-deviations.md
  - Installing and testing: development.md
  - API reference:
      - starbench.catalog: api/catalog.md
      - starbench.scenes: api/scenes.md
      - starbench.sim: api/sim.md
      - starbench.processing: api/processing.md
      - starbench.eval: api/eval.md
