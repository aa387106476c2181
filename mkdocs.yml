site_name: so3jax
site_description: Pure-function JAX library for 3D rotations
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
    - search.highlight

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Conventions: conventions.md
  - Numerics: numerics.md
  - Solvers and examples: examples.md
  - Shapes and types: typing.md
  - Migrating:
      - From scipy Rotation: migration-scipy.md
      - From jaxlie SO3: migration-jaxlie.md
  - API reference:
      - SO(3) on matrices: api/so3.md
      - Quaternions (so3jax.quat): api/quat.md
      - Euler angles (so3jax.euler): api/euler.md
      - Modified Rodrigues parameters (so3jax.mrp): api/mrp.md
      - Other representations: api/representations.md
      - Finite groups: api/groups.md
      - Interpolation and splines: api/interpolation.md
      - Averaging and alignment: api/averaging.md
      - Interop: api/interop.md
      - Pose fitting (so3jax.fitting): api/fitting.md
      - Rotation averaging (so3jax.averaging): api/rotation-averaging.md

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences

extra_javascript:
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              # "R1, R2: ..." documents two parameters at once.
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_signature_annotations: true
            separate_signature: true
            heading_level: 3
            members_order: source
