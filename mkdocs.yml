site_name: torchrl-pcm
site_description: Policy-conditioned environment models (PCM, Chen et al. ICML 2024) for TorchRL
repo_name: torchrl-pcm
docs_dir: docs
strict: true

theme:
  name: readthedocs
  highlightjs: true
  hljs_languages: [python, bash, yaml, json]
  navigation_depth: 3

nav:
  - Home: index.md
  - Install: install.md
  - Quickstart: quickstart.md
  - Concepts: concepts.md
  - Data: data.md
  - How-to:
      - Off-policy evaluation: howto/ope.md
      - Policy selection: howto/ops.md
      - Model predictive control: howto/mpc.md
  - Command line: cli.md
  - Reliability: reliability.md
  - API reference: api.md
  - Benchmarks: benchmarks.md
  - Scaling out: scaling.md

exclude_docs: |
  _hooks/

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

hooks:
  - docs/_hooks/cli_help.py
  - docs/_hooks/docstring_roles.py

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight:
      use_pygments: false
  - pymdownx.superfences

plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/_hooks/griffe_docstrings.py:SplitNameLists
            docstring_options:
              warn_missing_types: false
              trim_doctest_flags: true
            docstring_style: google
            docstring_section_style: table
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: false
            heading_level: 2
            filters: ["!^_"]
            show_if_no_docstring: false
