# What a trained lalo policy must reach under the paper's protocol (lalo-eval: 2000 worlds x 20 s,
# random commands, domain randomization and pushes on). lalo-eval checks every row against each
# group's aggregate and reports it as met / missed (by how much) / not measured, in report.md
# ("Targets") and eval.json (groups.<name>.targets). Use your own file with --targets FILE.
#
# Each row: metric (a lalo-eval metric, or one of the derived ones below), exactly one of
# max (value must be <= it) / min (value must be >= it), and source (where the number comes from).
# Derived metrics:
#   height_error_worst_bin   largest mean |h_b - z_b*| of the commanded-height bins with data
#   payload_survival_rate    survival in one payload-sweep cell (cell: {base: kg, box: kg});
#                            needs --payload-grid with that cell, else "not measured"

targets:
  - {metric: survival_rate, min: 0.99, source: "survival >= 99 % over 20 s with randomization and pushes"}
  - {metric: height_error, max: 0.02, source: "mean |height error| <= 2 cm"}
  - {metric: height_error_worst_bin, max: 0.02, source: "<= 2 cm across the commanded height range"}
  - {metric: lin_vel_error, max: 0.15, source: "linear-velocity tracking error <= 0.15 m/s"}
  - {metric: yaw_rate_error, max: 0.2, source: "yaw-rate tracking error <= 0.2 rad/s (issue #17)"}
  - {metric: speed_ratio_forward, min: 0.8, source: "walks forward at >= 80 % of the command (issue #17)"}
  - {metric: speed_ratio_backward, min: 0.8, source: "walks backward at >= 80 % of the command (issue #17)"}
  - {metric: speed_ratio_sideways, min: 0.8, source: "steps sideways at >= 80 % of the command (issue #17)"}
  - {metric: yaw_ratio_turn, min: 0.8, source: "turns in place at >= 80 % of the commanded rate (issue #17)"}
  - {metric: in_place_swing_fraction, min: 0.5, source: "steps in place at a zero walk command (issue #17)"}
  - {metric: impact_force_p99_bw, max: 3.0, source: "touch-down impact p99 <= 3x body weight (issue #17)"}
  - {metric: est_mse_vx, max: 2.15e-3, source: "paper §IV-C: estimator MSE v_x 2.15e-3"}
  - {metric: est_mse_vy, max: 8.86e-4, source: "paper §IV-C: estimator MSE v_y 8.86e-4"}
  - {metric: est_mse_height, max: 1.0e-4, source: "estimator MSE height <= 1e-4"}
  - {metric: payload_survival_rate, cell: {base: 10.0, box: 0.0}, min: 0.99, source: "stable with +10 kg on the base"}
  - {metric: payload_survival_rate, cell: {base: 0.0, box: 5.0}, min: 0.99, source: "stable with a 5 kg box held by the arms"}
  - {metric: payload_survival_rate, cell: {base: 10.0, box: 5.0}, min: 0.99, source: "stable with both"}
