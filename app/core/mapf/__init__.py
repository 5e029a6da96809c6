"""Multi-agent path finding on the grid: the single-agent space-time A* (``astar``) and its compiled form against
held paths (``spacetime``), LaCAM* with PIBT (``lacam``, compiled in ``lacam_kernel``), the anytime large
neighbourhood search that lowers the sum of costs (``neighbourhood_search``), MAPF-LNS2's collision repair
(``collision_repair``), CBS (``cbs``) and the repair ladder that chooses among them (``repair``). Never imports
``app.core.tensor`` or ``app.core.loop``.
"""
