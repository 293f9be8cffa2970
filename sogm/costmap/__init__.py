"""Risk costmaps from SOGMs: static and dynamic risk (risk.py) and nav2-convention uint8 layers (nav2.py)."""

from sogm.costmap.nav2 import INSCRIBED, LETHAL, NO_INFORMATION, Nav2Costmap, risk_to_cost
from sogm.costmap.risk import RiskConfig, RiskMaps, compute_risk, hysteresis, radial_kernel, temporal_kernel

__all__ = ["INSCRIBED", "LETHAL", "NO_INFORMATION", "Nav2Costmap", "RiskConfig", "RiskMaps", "compute_risk",
           "hysteresis", "radial_kernel", "risk_to_cost", "temporal_kernel"]
