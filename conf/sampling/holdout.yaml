# Published folder name for restricted.
defaults:
  - restricted
