"""imaginenav_eval: the grid-mesh simulator, demonstrators, agents, metrics and reports."""
