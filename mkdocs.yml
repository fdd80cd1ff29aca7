# The docs site: `.venv/bin/mkdocs build --strict` (tests/test_docs.py runs it), or
# `.venv/bin/mkdocs serve` to browse it. Needs the `docs` extra (scripts/setup installs it).
site_name: omniunet-edge
site_description: The OmniUnet terrain-segmentation runtime for planetary rovers
docs_dir: docs
# site/ is the default output folder (ignored by git)

# Every link checked, anchors too: a broken one fails `mkdocs build --strict`.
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

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          # the runtime (omniunet_edge), the export (omniunet_export) and the bench (omniunet_bench)
          paths: [".", "export", "benchmarks"]
          options:
            docstring_style: google
            docstring_options:
              # omniunet_edge.serve.client.request documents rgb, depth and thermal, which carry
              # no annotation (any array); the text says what each takes
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            heading_level: 3

nav:
  - Home: index.md
  - Layout and install: layout.md
  - "Segmenter: the rover API": segmenter.md
  - The camera rig: camera-rig.md
  - Running on the rover: rover.md
  - Replay a traverse: replay.md
  - "Relabel a campaign: omniunet-fleet": fleet.md
  - "Before flying: omniunet-check": check.md
  - "A map that knows when it is wrong": confidence.md
  - Export: export.md
  - INT8 on the CPU: int8.md
  - Benchmark: benchmark.md
  - Reliability: reliability.md
  - The ONNX contract and exactness: contract.md
  - API reference: api.md
