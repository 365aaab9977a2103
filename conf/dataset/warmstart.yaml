# Transitions seen by one SAC agent per task over 1M steps (the 2024 release).
name: warmstart
folder: warmstart
