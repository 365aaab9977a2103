# compo demo: the whole pipeline, small.
defaults:
  - shared
  - _self_
  - experiment: null
  - debug: null

demo:
  out: ${paths.runs}/demo   # everything the demo writes goes below this folder
