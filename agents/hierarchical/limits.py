"""Bounds of the hierarchical controllers' setups, shared with the command line (a module
without the heavy imports of the designs, so that ``paracoord`` starts quickly)."""

#: Largest ratio ``N = T_H / T_L`` of a setup (``--N``, ``--Ni``, ``hier table --N``, the
#: node factory's params). The report's are 18 to 57 and the longest scenario has 800 lower
#: steps (200 s of 0.25 s), so a larger ``N`` releases the upper layer once; the designs'
#: work grows with ``N`` (a ratio of 1e20 ran for ever), while 2000 still takes about 1 s.
MAX_RATIO = 2000
