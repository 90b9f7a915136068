site_name: reshil
site_description: Human-in-the-loop residual reinforcement learning (Res-HIL) on TorchRL
docs_dir: docs
site_dir: site
strict: true
theme:
  name: mkdocs
markdown_extensions:
  - tables
  - toc:
      permalink: false
validation:
  links:
    anchors: warn
    unrecognized_links: warn
    absolute_links: warn
    not_found: warn
  omitted_files: warn
nav:
  - Overview: index.md
  - Tasks: tasks.md
  - Concepts: concepts.md
  - Demonstrations and ACT: base-policy.md
  - Training and recipes: training.md
  - Config reference: config.md
  - The loss in your own TorchRL project: loss.md
  - A human in the loop: human-in-the-loop.md
  - Your own robot: robot.md
  - Results: results.md
  - Benchmarks: benchmarks.md
  - Notes: notes.md
  - Layout: layout.md
