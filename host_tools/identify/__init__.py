"""``ieha-ctl identify``: fit model parameters to a recorded trace, say which the trace cannot tell, give
intervals that cover, and design a trajectory that makes them identifiable (the paper's future work: leakage
and compressibility drift with time and temperature, so identify them on the running actuator).

Modules: ``model`` (trace → commands, noise-weighted residual and Jacobian), ``fit`` (bounded log-space
multi-start fit with continuation over the trace length), ``identifiability`` (rank, conditioning,
correlations, linearised parametric bootstrap), ``design`` (closed-loop excitation design), ``core``
(``identify()``), ``command`` (the CLI).
"""

from .core import DEFAULT_NAMES, format_result, identify
from .model import FIT_SIGNALS, IdentifyInputError, base_params

__all__ = ["DEFAULT_NAMES", "FIT_SIGNALS", "IdentifyInputError", "base_params", "format_result", "identify"]
