# The documentation site: `pip install -e ".[docs]" && mkdocs build --strict` (CI: .ci/run).
# The pages are Markdown under docs/, written to read on the repository browser first: their
# links to files outside docs/ (benchmarks/results/..., recipes/...) are relative paths that
# mkdocs cannot resolve inside the site. They are reported at INFO (validation below), not as
# warnings, so --strict fails on broken links between pages and on docstring problems only;
# tests/test_repo_hygiene.py checks that every relative path in every .md file exists.
site_name: semi-torchrl
site_description: Sequential Masking Imitation Learning (SEMI) for driving, on TorchRL and highway-env
docs_dir: docs
theme:
  name: mkdocs
exclude_docs: |
  results/
nav:
  - Home: index.md
  - Protocol: protocol.md
  - Methods: methods.md
  - Extending: extending.md
  - Reproducibility: reproducibility.md
  - Scaling: scaling.md
  - Results: results.md
  - Tuning: tuning.md
  - Formats: formats.md
  - Design: DESIGN.md
  - API:
      - semi_torchrl: api/index.md
      - envs: api/envs.md
      - data: api/data.md
      - modules: api/modules.md
      - objectives: api/objectives.md
      - methods: api/methods.md
      - trainers: api/trainers.md
      - evaluation: api/evaluation.md
      - distributed: api/distributed.md
      - pipeline: api/pipeline.md
      - utils: api/utils.md
validation:
  omitted_files: warn
  absolute_links: info
  unrecognized_links: info
  anchors: warn
  links:
    not_found: info
    anchors: warn
    absolute_links: info
    unrecognized_links: info
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: false
            show_submodules: false
            members_order: source
            filters: ["!^_"]
            heading_level: 2
