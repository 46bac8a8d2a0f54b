# The documentation site: mkdocs build --strict -d /tmp/site  (pip install mkdocs mkdocs-material)
site_name: margin
site_description: Statistically safe margins around vital anatomy for image-guided robotic surgery
docs_dir: docs
exclude_docs: |
  hooks/

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

hooks:
  - docs/hooks/cli_reference.py          # generates reference/cli.md from the Typer app
  - docs/hooks/report_schema.py          # generates reference/report-schema.md from the output files' models
  - docs/hooks/gfm_tables.py             # `\|` in a table's code, as GitHub wants it, shown as |

markdown_extensions:
  - toc:
      permalink: true
  - tables
  - attr_list
  - admonition
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:                   # README.md sections and benchmarks/README.md, included, not copied
      base_path: !relative $config_dir
      check_paths: true

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Overview: index.md
  - Guide:
      - The case file: guide/case-file.md
      - Error budgets: guide/budgets.md
      - Two engines, nested levels: guide/engines.md
      - Outputs, reports and viewers: guide/outputs.md
      - Characterising the system: guide/characterise.md
      - Sensitivity: guide/sensitivity.md
      - Batches, sweeps and clusters: guide/batches.md
      - Verify and trajectory: guide/verify-trajectory.md
      - From Python: guide/python.md
  - Method:
      - Method in brief: method-summary.md
      - The method in full: method.md
  - CLI reference: reference/cli.md
  - Output schemas: reference/report-schema.md
  - Benchmarks: benchmarks.md
  - Development: development.md
