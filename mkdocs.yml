site_name: rovercore
site_description: Hamilton-Jacobi reachability verification of perception-based controllers
strict: true
# every page in the nav, every link and anchor resolved: a warning fails the strict build
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
docs_dir: docs
site_dir: site

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
    - search.highlight

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.details
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: false
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            show_if_no_docstring: true

nav:
  - Home: index.md
  - Getting started: getting_started.md
  - Concepts:
      - concepts/index.md
      - The closed loop: concepts/closed_loop.md
      - Control sets: concepts/control_sets.md
      - Exact and conservative: concepts/labels.md
      - Time: concepts/time.md
      - Numerical margin and stability: concepts/margin.md
      - Leaving the grid: concepts/domain.md
      - Sampled-data controllers: concepts/sampled_data.md
      - Three-valued verdicts by refinement: concepts/refinement.md
      - State-dependent bounds: concepts/state_dependent.md
  - Guide:
      - guide/index.md
      - Your own dynamics: guide/dynamics.md
      - Your own controller: guide/controller.md
      - Your own error bound: guide/error_bound.md
      - Falsifying: guide/falsify.md
  - Case studies:
      - cases/index.md
      - Aircraft taxiing: cases/taxinet.md
      - Rover: cases/rover.md
      - HJ vs set-based: cases/set_comparison.md
  - Scale-out: scale_out.md
  - Architecture: architecture.md
  - API reference:
      - api/index.md
      - Describing a problem: api/problem.md
      - Controllers: api/controllers.md
      - Control sets and bounds: api/bounds.md
      - Verification: api/verification.md
      - The HJ solver: api/solver.md
      - Rollouts and replay: api/rollout.md
      - Falsifiers: api/falsify.md
      - Scale-out: api/parallel.md
      - Case studies: api/cases.md
  - Results:
      - results/index.md
      - Aircraft taxiing: results/taxinet.md
      - Rover: results/rover.md
      - HJ vs set-based: results/set_comparison.md
      - Speed: results/benchmarks.md
      - Scale-out: results/scale_out.md
      - Soundness harness: results/soundness.md
  - Changelog: changelog.md
