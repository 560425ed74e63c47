# The docs site: `make docs` builds it strictly (every warning an error) into site/.
site_name: strl
site_description: Spiking transformers for offline RL, with energy accounting and neuromorphic export
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
    - toc.follow
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Commands: commands.md
  - The model and the paper's choices: model.md
  - Training and speed: speed.md
  - Reproduction: reproduction.md
  - Energy: energy.md
  - Deploying: deploying.md
  - D4RL maze2d: maze2d.md
  - Layout and design: design.md
  - Python API: api.md
  - Changelog: changelog.md
