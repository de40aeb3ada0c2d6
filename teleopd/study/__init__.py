"""Studies at scale (``teleopd sweep``, ``teleopd sweep-report``): a spec of variants and parameters,
flown run by run through the same runner and report code as ``teleopd sim`` and ``teleopd report``."""
