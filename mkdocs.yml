# The documentation site: `make docs` builds it into site/ (open site/index.html). The guides are
# docs/*.md; the reference pages are generated from the sources (docs/hooks/reference.py).
site_name: Digital Clay
site_description: Control, simulation and analysis software for Digital Clay pin-array shape displays
docs_dir: docs
site_dir: site
use_directory_urls: false
strict: true
exclude_docs: |
  hooks/
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true

hooks:
  - docs/hooks/reference.py

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [python]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            extensions:
              - docs/hooks/griffe_roles.py:RolesAsCode

nav:
  - Home: index.md
  - Guides:
      - Architecture: architecture.md
      - Calibration: calibration.md
      - Haptics: haptics.md
      - Supply line: supply.md
      - Networks: network.md
      - Teleoperation: teleoperation.md
      - Device protocol: protocol.md
      - WebSocket: websocket.md
      - Performance: performance.md
  - Tutorials: tutorials.md
  - Reference:
      - Python API: reference/python.md
      - Design tools: reference/design.md
      - Server, protocol and networks: reference/server.md
      - Command line: reference/cli.md
      - Device file: reference/device-file.md
      - HTTP API: reference/http.md
      - WebSocket messages: reference/websocket-messages.md
      - Rust crates: reference/rust.md
