site_name: scarajax
site_description: A differentiable JAX toolkit for the 2-DOF planar (SCARA-type) arm
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest
  palette:
    - scheme: default
      primary: white
      accent: amber
      toggle:
        icon: material/weather-night
        name: Dark mode
    - scheme: slate
      primary: black
      accent: amber
      toggle:
        icon: material/weather-sunny
        name: Light mode

# pages of the site; the API reference and the experiments (results.md and a page per script) are
# appended by docs/hooks/pages.py
nav:
  - Home: index.md
  - Install and quick start: install.md
  - API tour: tour.md
  - Command line: cli.md
  - Layout and architecture: architecture.md

hooks:
  - docs/hooks/pages.py
  - docs/hooks/cli_flags.py

exclude_docs: |
  hooks/
  figures/**/*.txt

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: "¤"
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

extra_javascript:
  - javascripts/mathjax.js
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js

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
              - docs/hooks/docstring_lists.py:DocstringLists
            docstring_style: null
            show_root_heading: false
            show_root_toc_entry: false
            show_source: false
            show_if_no_docstring: true
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            members_order: source
            heading_level: 2
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            scoped_crossrefs: true
            relative_crossrefs: true
            filters: ["!^_"]
