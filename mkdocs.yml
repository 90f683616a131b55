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
  - Gradients and fitting: gradients.md
  - Sweeps and presets: sweeps.md
  - Validation: validation.md
  - Solver and stability: solver.md
  - Performance: performance.md
  - Trajectory files: trajectory.md
  - API reference: api.md
theme:
  name: mkdocs
plugins:
  - search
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
