# Published folder name for uniform.
defaults:
  - uniform
