# The documentation site: `mkdocs build --strict` (the docs extra: pip install -e '.[docs]'), as .ci/run does.
# The scenario reference, the module list, the bus roles and the benchmark results are generated at
# build time from the code and benchmarks/results/ by docs/hooks/generate.py, so they cannot drift.
site_name: dmpc
site_description: Distributed MPC for multi-zone buildings, over Eclipse Zenoh
docs_dir: docs
site_dir: build/site
strict: true
exclude_docs: |
  hooks/
hooks:
  - docs/hooks/generate.py
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
extra_css:
  - stylesheets/extra.css
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts and architecture: architecture.md
  - Scenarios:
      - Writing a scenario: scenarios.md
      - Scenario reference: reference/scenario.md
  - Command-line reference: reference/cli.md
  - Plants: plants.md
  - Deployment: deployment.md
  - Faults: faults.md
  - Records and replay: records.md
  - Dashboard: dashboard.md
  - Python API: api.md
  - Results: results.md
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          # the installed layout (dmpc.agents is agents/, ...), staged as symlinks by the hook
          paths: [build/docs-packages]
          options:
            # the docstrings are reStructuredText; this turns their roles, literals, :: blocks and tables into Markdown
            extensions:
              - docs/hooks/rst_docstrings.py:RstToMarkdown
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
