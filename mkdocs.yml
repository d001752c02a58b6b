# The reference of qnash, built with MkDocs (Material): `mkdocs build --strict` (CI runs it
# through tests/test_docs.py; every relative link and anchor is checked). The command
# reference (docs/cli.md) is generated from the CLI at build time by docs/hooks.py.
site_name: qnash
site_description: Quantized distributed Nash equilibrium seeking under DoS attacks, emulated
docs_dir: docs
site_dir: site
repo_url: null
strict: true
validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
hooks:
  - docs/hooks.py
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.superfences
nav:
  - Home: index.md
  - Use:
      - Commands: commands.md
      - Command reference: cli.md
      - Config: config.md
      - Games: games.md
      - Attackers: attackers.md
      - Sweeps: sweeps.md
      - Python API: api.md
  - Look:
      - Figures: figures.md
      - Foxglove: foxglove.md
      - The MCAP trace: trace.md
  - Run across hosts:
      - The emulation and wire: emulation.md
      - Deployment and security: deployment.md
  - The paper:
      - Two readings of Algorithm 1: algorithm.md
      - What the reproduction shows: reproduction.md
  - Develop:
      - Tests and layout: development.md
      - Benchmarks: benchmarks.md
