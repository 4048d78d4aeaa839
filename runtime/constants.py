"""Every number of the paper, at one named place.

Zhu, Wang, Pu, Hu, Wang and Ke, "Safe, efficient, and comfortable velocity control based
on reinforcement learning for autonomous driving", Transportation Research Part C 117,
102662 (2020). Equation numbers refer to the LaTeX source in ../shared/paper/.

Deviations from the paper are listed once, in docs/deviations.md (the README's list is
generated from it); each entry names the code that implements it.
"""

from __future__ import annotations

import math

# Kinematic point-mass update, eq. (update): simulation interval Delta T.
DT_S: float = 0.1
CONTROL_RATE_HZ: float = 1.0 / DT_S

# Action bounds: tanh output scaled to [-3, 3] m/s^2 (section "Network Architecture").
ACCEL_MIN_MPS2: float = -3.0
ACCEL_MAX_MPS2: float = 3.0

# Safety feature, eq. (ttcfeature): F_TTC = log(TTC / 7) for 0 < TTC <= 7 s.
# 7 s is the 10th percentile of TTC in the NGSIM events (Fig. "ttc").
TTC_THRESHOLD_S: float = 7.0

# Efficiency feature, eqs. (lognormal) and (hdwfeature): lognormal pdf of time headway,
# mu and sigma fitted to the NGSIM headways.
HEADWAY_LOGNORM_MU: float = 0.4226
HEADWAY_LOGNORM_SIGMA: float = 0.4365

# Comfort feature, eq. (jerkfeature): F_jerk = jerk^2 / 3600, where
# 3600 = ((3 - (-3)) / 0.1)^2 is the largest possible squared jerk.
JERK_BASE_M2PS6: float = ((ACCEL_MAX_MPS2 - ACCEL_MIN_MPS2) / DT_S) ** 2

# Reward weights, eq. (totalfeature): r = w1 F_TTC + w2 F_headway - w3 F_jerk, all 1.
W_TTC: float = 1.0
W_HEADWAY: float = 1.0
W_JERK: float = 1.0

# --- Deviations from the paper (see README "Deviations from the paper") -------------
# F_TTC -> -inf as TTC -> 0. The project floors TTC here before taking the log, so the
# reward is always finite: F_TTC >= log(TTC_FLOOR_S / 7) = -6.55.
TTC_FLOOR_S: float = 0.01
F_TTC_MIN: float = math.log(TTC_FLOOR_S / TTC_THRESHOLD_S)

# Evaluation thresholds used by the paper's results section.
MIN_TTC_DANGER_S: float = 5.0  # "minimum TTC below 5 s" share
HEADWAY_BAND_S: tuple[float, float] = (1.0, 2.0)  # "headways within 1-2 s"

# Results the paper reports (section "Results"), for side-by-side tables.
PAPER_HUMAN_MIN_TTC_BELOW_5S_SHARE: float = 0.35  # "Nearly 35% of NGSIM minimum TTCs were lower than 5s"
PAPER_DDPG_MIN_TTC_BELOW_5S_SHARE: float = 0.08  # "only about 8% of DDPG minimum TTCs"
PAPER_DDPG_STEP_REWARD: float = 0.64  # average step reward once training converges (Fig. "train")
PAPER_EVENTS: int = 1341  # car-following events the paper extracted from NGSIM I-80
PAPER_DDPG_JERK_RANGE_MPS3: float = 5.0  # DDPG jerk "-5 to 5 m/s^3" (Fig. "jerkres")
PAPER_HUMAN_JERK_RANGE_MPS3: float = 10.0  # NGSIM jerk "-10 to 10 m/s^3"
PAPER_HUMAN_HEADWAY_RANGE_S: tuple[float, float] = (0.0, 6.0)  # NGSIM headways "0s to 6s" (Fig. "hdwres")

# Table I and section "Exploration Noise of Action" live in train/rl/config.py (torch side).
