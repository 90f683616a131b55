# API reference from the docstrings: `make docs` (or `mkdocs build --strict`) writes out/site/.
# tests/test_docs.py builds it with --strict, so a docstring or page that breaks it fails the tests.
site_name: jpbf
site_description: Differentiable Position Based Fluids (Macklin & Müller 2013) in JAX
docs_dir: docs
site_dir: out/site  # out/ is git-ignored
nav:
  - Home: index.md
  - Command line: cli.md
  - Scene files: scenes.md
  - Walls as boundaries: walls.md
  - Bodies as boundaries: boundaries.md
  - Gradients: gradients.md
  - Fitting to observations: fitting.md
  - Design optimisation: design.md
  - Sweeps and presets: sweeps.md
  - Validation: validation.md
  - Solver and stability: solver.md
  - Performance: performance.md
  - How the speed came about: performance_history.md
  - How the boundaries came about: boundaries_history.md
  - Trajectory files: trajectory.md
  - ParaView and Blender: export.md
  - Tutorials (notebooks):
      - Quickstart: tutorials/01_quickstart.ipynb
      - Parameter identification: tutorials/02_parameter_identification.ipynb
      - Sweeps and the speed–accuracy trade: tutorials/03_sweeps_and_tradeoffs.ipynb
      - Containers, events and surfaces: tutorials/04_containers.ipynb
      - Validation: tutorials/05_validation.ipynb
      - Inverse design: tutorials/06_inverse_design.ipynb
  - Architecture: architecture.md
  - API reference: api.md
theme:
  name: mkdocs
plugins:
  - search
  # The notebooks (docs/tutorials/ links to notebooks/), shown as committed: without outputs.
  - mkdocs-jupyter:
      execute: false
      include_source: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: true
            separate_signature: true
markdown_extensions:
  - toc:
      permalink: true
  - admonition
