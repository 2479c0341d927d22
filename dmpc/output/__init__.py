"""Run output: the run directory (``rundir``), its figures (``plots``), the KPIs (``kpis``) and the
atomic file writes they share (``atomic``)."""
