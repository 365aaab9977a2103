# The 2023 release's random-like data; distinct from warmstart.
name: random
