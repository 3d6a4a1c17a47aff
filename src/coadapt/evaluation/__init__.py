"""What a run achieved: greedy replays of its policies (:mod:`.evaluate`, :mod:`.policies`), the
exact optimum of its world (:mod:`.optimum`), and its analysis, computed once
(:mod:`.run_analysis`)."""
