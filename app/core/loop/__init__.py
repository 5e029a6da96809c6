"""The refinement loop (paper Algorithm 1) and its baselines (``refine``), the constraints and their text
(``constraints``, stored compactly by ``compact``), the planner protocol (``planner``) and the built-in planner
(``builtin_planner``). Uses ``app.core.tensor`` and ``app.core.mapf``; an LLM planner is handed in from outside.
"""
