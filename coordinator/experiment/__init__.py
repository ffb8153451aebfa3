"""``phalanx experiment``: the seed's experiments (chapters 4-5) as one command.

A spec (TOML, ``experiments/*.toml``) names the takes, the fixed settings and
a grid; every cell of the grid runs ``trials`` times, each trial its own seed
and its own small JSON file (``spec``: the format and its checks; ``run``:
preparing the data and running the trials; ``summary``: the tables, box plots
and the seed's published numbers beside ours, from ``seed_tables.toml``).
"""
