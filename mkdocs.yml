# The docs site: `make docs` builds it into site/ (`mkdocs serve` for a live preview). The pages are plain
# markdown under docs/, readable on GitHub as they are; the tests build the site with --strict, so a broken
# link or a page missing from the nav fails them.
site_name: robomutual
site_description: Train a robot policy on prompts of one modality, command it with any (Robo-MUTUAL)
repo_name: robomutual
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      toggle: {icon: material/brightness-7, name: Dark mode}
    - scheme: slate
      toggle: {icon: material/brightness-4, name: Light mode}
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
validation:
  omitted_files: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Your data: data.md
  - The method: method.md
  - Experiments: experiments.md
  - Serving: serving.md
  - Results:
      - Results: results.md
      - The diagnostic ladder: ladder.md
  - Architecture: architecture.md
  - CLI reference: cli.md
  - Changelog: changelog.md
