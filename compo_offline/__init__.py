"""compo-offline: offline compositional RL on the 256 CompoSuite tasks (robosuite 1.5 + MuJoCo)."""

__version__ = "0.1.0"
