"""The paper's Tables 3 and 4, reproduced over 5 seeds: the code behind
``python benchmarks/paper_tables.py``, one job a module, each using only those above it:

- ``cells.py``: what the tables hold: their rows, the cell (one configuration) each row
  reads, each run's resolved configuration, and the paper's figures, read from
  ``paper_figures.yaml``.
- ``runs.py``: a run's directory, training, continuing or restarting it, and running many
  ``--jobs`` at a time.
- ``records.py``: what a finished run left, read from its directory or from the committed
  JSON files.
- ``stats.py``: the statistics over seeds: mean and spread, changes paired by seed,
  FedSkill's rank, Kendall's tau against the paper's ordering.
- ``render_comparisons.py`` and ``render.py``: the Markdown, from a table's JSON document alone.
- ``documents.py``: a table's JSON document built from its runs' records, and writing it
  with its Markdown.
- ``cli.py``: the command line.

The benchmark scripts import their siblings by name (``benchmarks/`` is the first entry of
``sys.path`` when one runs); so does this package (``cli_train``), and the tests find it the
same way (pytest's ``pythonpath``).
"""
