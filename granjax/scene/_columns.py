"""Column names of the CSV tables a fit writes (and the figures read): one place for both.

Data tables have one row per data point (``velocity.csv``, ``density.csv``, ``flow.csv``,
``h_stop.csv``, ``h_start.csv``, ``profile.csv``): the canonical input columns, the error bar
used (``*_err_used``, after any estimated scale), the model there (``*_model``) with its
1-sigma band half-width (``*_model_err``) and the normalised residual. Model tables
(``model.csv``, ``profile_model.csv``) hold the curves on a fine grid with their bands.
"""

PROFILE_ID = "profile_id"
RESIDUAL = "residual"
STATUS = "status"
FIDELITY = "fidelity"

# Couette (``y``: model.csv's distance from the moving wall in the scene's length unit, ``n`` times the
# bead diameter, where the scene has one)
N, Y = "n", "y"
V, V_ERR_USED, V_MODEL, V_MODEL_ERR = "v", "v_err_used", "v_model", "v_model_err"
RHO, RHO_ERR_USED, RHO_MODEL, RHO_MODEL_ERR = "rho", "rho_err_used", "rho_model", "rho_model_err"
PHI_MODEL = "phi_model"

# incline
THETA_DEG, TAN_THETA, H, Z = "theta_deg", "tan_theta", "h", "z"
U, U_ERR_USED = "u", "u_err_used"
FR, FR_ERR_USED, FR_MODEL = "Fr", "Fr_err_used", "Fr_model"
H_OVER_H_STOP, H_STOP_AT_RUN = "h_over_h_stop", "h_stop_model"
H_STOP, H_STOP_ERR_USED, H_STOP_MODEL, H_STOP_MODEL_ERR = "h_stop", "h_stop_err_used", "h_stop_model", "h_stop_model_err"
H_START, H_START_ERR_USED, H_START_MODEL, H_START_MODEL_ERR = ("h_start", "h_start_err_used", "h_start_model",
                                                               "h_start_model_err")
X_GRID, FR_LINE, FR_LINE_ERR = "h_over_h_stop", "Fr_model", "Fr_model_err"
XI, XI_ERR, XI_LAW, XI_LAW_ERR, N_PROFILES = "xi", "xi_err", "xi_law", "xi_law_err", "n_profiles"
V_SLIP, V_SLIP_ERR = "v_slip", "v_slip_err"
