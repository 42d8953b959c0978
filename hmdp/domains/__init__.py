"""Benchmark domains as flat tabular MDPs (and, where they have one, MAXQ task graphs).

- :mod:`hmdp.domains.taxi`: Taxi (Dietterich 2000), N x N grids, k terminals, slip, Fickle Taxi;
  gymnasium's Taxi-v4 exactly at size 5 with 4 terminals.
- :mod:`hmdp.domains.goalnav`: GoalNav (the CHIRL paper, section 4.3.1): navigation to one of
  four destinations on the Taxi map, one context variable.
- :mod:`hmdp.domains.jctnav`: JctNav (the CHIRL paper, section 4.3.2): a 32 x 32 cross junction,
  contexts traffic rule (RS, LS) -> intention (ST, TL, TR).

Each module's ``make`` returns a :class:`Domain` (``.mdp``, ``.graph``, ``.features``, ...).
"""

from hmdp.domains import goalnav, jctnav, taxi
from hmdp.domains._domain import Domain

__all__ = ["Domain", "goalnav", "jctnav", "taxi"]
