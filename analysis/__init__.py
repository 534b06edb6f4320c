"""po4ao.analysis: telemetry metrics, controller comparison, figures, the experiment report, the
linear control-law estimate (`control_law`) and `po4ao analyze` (module `po4ao.analysis.analyze`)."""

from .compare import check_same_turbulence, compare, jsonable
from .report import write_report
from .telemetry_metrics import Telemetry, controller_metrics, episode_residuals, load, modal_psd, tilt_psd

__all__ = ["Telemetry", "load", "controller_metrics", "modal_psd", "tilt_psd", "episode_residuals",
           "check_same_turbulence", "compare", "jsonable", "write_report"]
