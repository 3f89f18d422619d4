"""Regenerate h_stop.csv and flow.csv from parameters.toml (run once; not used by the fit)."""
import math
import tomllib
from pathlib import Path

here = Path(__file__).parent
p = tomllib.loads((here / "parameters.toml").read_text())["forterre_pouliquen_2003_glass"]
t1, t2 = (math.tan(math.radians(p[k])) for k in ("delta_1_deg", "delta_2_deg"))
L = p["L_mm"]
rows = ["theta_deg,h_stop,h_stop_err"]
for th in range(22, 33):
    t = math.tan(math.radians(th))
    hs = L * (t2 - t) / (t - t1)
    rows.append(f"{th},{hs:.6g},{0.05 * hs:.4g}")
(here / "h_stop.csv").write_text("\n".join(rows) + "\n")
sf = p["steady_flow"]
(here / "flow.csv").write_text(f"theta_deg,h,u,u_err\n{sf['theta_deg']},{sf['h_mm']},{sf['u_m_per_s']},0.005\n")
