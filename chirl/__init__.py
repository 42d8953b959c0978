"""chirl: Context-Hierarchy Inverse Reinforcement Learning on top of :mod:`hmdp`."""

__all__: list[str] = []
