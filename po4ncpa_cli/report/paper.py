"""The paper's numbers (Taskin et al. 2026, Sec. 2.4 and 3), typed in from its text, as data.

Where the paper gives no number the report shows a dash.
"""

from __future__ import annotations

#: Strehl in percent, RMSE in nm (median +- std over frames, and min / max where given).
PAPER: dict[tuple[str, str], dict[str, dict[str, float]]] = {
    ("svc", "static"): {
        "po4ncpa": {"strehl_percent": 99.57, "median_rmse_nm": 74.9, "rmse_std_nm": 33.0},
        "open_loop": {"strehl_percent": 98.85},
        "fitting": {"strehl_percent": 99.74},
        "fitting_delay": {},
    },
    ("vvc", "static"): {
        "po4ncpa": {"strehl_percent": 99.27, "median_rmse_nm": 131.2, "rmse_std_nm": 49.0},
        "open_loop": {"strehl_percent": 98.85},
        "fitting": {"strehl_percent": 99.81},
        "fitting_delay": {},
    },
    ("svc", "dynamic"): {
        "po4ncpa": {"median_rmse_nm": 67.6, "rmse_std_nm": 22.0, "rmse_min_nm": 42.8, "rmse_max_nm": 121.7},
        "open_loop": {"strehl_percent": 98.85},
        "fitting": {"strehl_percent": 99.74},
        "fitting_delay": {"strehl_percent": 99.63},
    },
    ("vvc", "dynamic"): {
        "po4ncpa": {"strehl_percent": 99.24, "median_rmse_nm": 105.8, "rmse_std_nm": 17.0, "rmse_min_nm": 71.2,
                    "rmse_max_nm": 219.7},
        "open_loop": {"strehl_percent": 98.85},
        "fitting": {"strehl_percent": 99.81},
        "fitting_delay": {"strehl_percent": 99.62},
    },
}
#: Paper Table 1: median NCPA wavefront RMSE (nm), +- its spread.
PAPER_NCPA_RMS_NM = (266.0, 9.0)
#: The paper's protocol (Sec. 3): (episodes, steps, frames left out).
PAPER_PROTOCOL = {"static": (500, 20, 3), "dynamic": (10, 5000, 500)}
