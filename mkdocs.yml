site_name: qsa_jax
site_description: Differentiable Quaternionic Shape Analysis in JAX
repo_url: https://github.com/qsa-jax/qsa_jax
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
plugins:
  - search
  - mkdocs-jupyter:
      execute: false
      include_source: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          options:
            docstring_style: numpy
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_symbol_type_heading: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            show_if_no_docstring: false
nav:
  - Home: index.md
  - Conventions and errata: conventions.md
  - API vocabulary: api.md
  - Tutorials:
      - Fitting a curvature potential: tutorials/fit_rho.ipynb
      - As-isometric-as-possible spin transformations: tutorials/aiap.ipynb
      - Thesis figures: tutorials/thesis_figures.ipynb
      - The conformal shape space: tutorials/shape_space.ipynb
  - Numerical notes: numerics.md
  - Curvature flow: flow.md
  - Genus g and closing conditions: genus.md
  - Surfaces with boundary: boundary.md
  - As-isometric-as-possible solvers: aiap.md
  - Errors: errors.md
  - Collections (batch): batch.md
  - Fidelity to the thesis: fidelity.md
  - API reference:
      - qsa_jax: reference/package.md
      - quaternion: reference/quaternion.md
      - mesh: reference/mesh.md
      - geometry: reference/geometry.md
      - dirac: reference/dirac.md
      - linalg: reference/linalg.md
      - spin: reference/spin.md
      - fit: reference/fit.md
      - losses: reference/losses.md
      - inverse: reference/inverse.md
      - aiap: reference/aiap.md
      - flow: reference/flow.md
      - spectral: reference/spectral.md
      - verify: reference/verify.md
      - viz: reference/viz.md
      - batch: reference/batch.md
