"""The technician's console: the run's log and progress (labkit.ui.run), the end of a run as
text and JSON (labkit.ui.end), and streams that cannot break a run (labkit.ui.console)."""
from labkit.ui.end import EndSummary, end_lines
from labkit.ui.run import NON_TTY_PROGRESS_S, RunUI

__all__ = ["EndSummary", "NON_TTY_PROGRESS_S", "RunUI", "end_lines"]
