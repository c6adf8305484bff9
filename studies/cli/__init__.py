"""The ``sortcal`` subcommands of ``studies``, one module per command group.

- :mod:`studies.cli.simulate` — ``simulate``, ``demo`` and the ``study`` group;
- :mod:`studies.cli.study` — ``study table1 | score | montecarlo | figures | crb``;
- :mod:`studies.cli.stream` — ``simulate-stream`` (and, through :mod:`studies.cli.line`, the line
  simulator's options of ``replay``);
- :mod:`studies.cli.controller` — ``controller-sim``.

:data:`calib.cli.COMMAND_MODULES` lists these modules one by one, because their commands sit
between other packages' in ``sortcal --help``. Every module here is light: argument definitions
only, the work imported when the command runs.
"""
