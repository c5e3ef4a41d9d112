site_name: mapfuse
site_description: Fuse point clouds and trajectories from different robots into one geo-referenced map
repo_url: https://github.com/mapfuse/mapfuse
edit_uri: ""
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest

hooks:
  - docs/hooks.py

exclude_docs: |
  /hooks.py
  /gen_config.py

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            show_source: false
            show_root_heading: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            docstring_style: sphinx

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - Commands:
      - Overview: commands/index.md
      - georef: commands/georef.md
      - anchor: commands/anchor.md
      - demo: commands/demo.md
      - register: commands/register.md
      - eval: commands/eval.md
      - map: commands/map.md
      - localize: commands/localize.md
      - posegraph: commands/posegraph.md
      - vo: commands/vo.md
      - relpose: commands/relpose.md
      - stereo and calibrate: commands/stereo.md
      - filter: commands/filter.md
      - pipeline: commands/pipeline.md
      - colorize: commands/colorize.md
      - obstacles: commands/obstacles.md
      - lod: commands/lod.md
      - view: commands/view.md
      - index: commands/index-tiles.md
      - batch: commands/batch.md
      - fuse: commands/fuse.md
      - tiled: commands/tiled.md
      - defaults: commands/defaults.md
  - Studies:
      - Overview: studies/index.md
      - Aerial/ground registration: studies/aerial-ground.md
      - Digital twin: studies/digital-twin.md
      - Panoramic-camera thesis: studies/panoramic-thesis.md
      - UAV obstacle-map thesis: studies/uav-obstacle-maps.md
      - Corner recovery: studies/corner-recovery.md
  - Configuration reference: configuration.md
  - How global registration works: global-registration.md
  - Benchmarks: benchmarks.md
  - References: references.md
  - API:
      - Data model and errors: api/core.md
      - Input and output: api/io.md
      - Registration: api/registration.md
      - Geo-referencing: api/georef.md
      - Evaluation: api/eval.md
      - Mapping, VO, obstacle maps, LOD: api/pipelines.md
      - Configuration: api/config.md
