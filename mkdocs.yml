site_name: jaxphal
site_description: A differentiable, jit-compiled JAX simulator and RL environment of a finger phalange moved by four muscle-tendon units
docs_dir: docs
site_dir: site
strict: true

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections

nav:
  - Home: index.md
  - Model: model.md
  - Performance: performance.md
  - RL: rl.md
  - API: api.md

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences

# arithmatex (generic) wraps math in \( \) and \[ \], which MathJax 3 finds by default.
extra_javascript:
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          # The checkout's envs/ and train/ install as jaxphal.envs and jaxphal.train
          # (setuptools package-dir), which griffe's static finder cannot follow; it
          # reads them from the checkout as the top-level packages envs and train, and
          # docs/api.md gives them their installed names as headings.
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
            filters: public
