"""The planner itself: random streams, the damage kernel, preservation sets, shell growth on the
Monte Carlo or analytic scorer, and the plan of a whole case. May import core, io and case."""
