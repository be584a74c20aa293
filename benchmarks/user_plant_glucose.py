"""A plant written from the README alone: blood-glucose regulation of a type-1 diabetic patient with
Bergman's minimal model.

    python train.py --scenario benchmarks.user_plant_glucose:glucose && python evaluate.py
    python benchmarks/never_worse.py --scenarios benchmarks.user_plant_glucose:glucose --seeds 0 1

``x = [plasma glucose G (mg/dL), remote insulin action X (1/min), plasma insulin I (mU/L)]``,
``u`` the insulin infusion rate (mU/min) in [0, 100], dt = 5 min (RK4, 5 substeps a step).

    dG/dt = -p1 (G - G0) - X G - renal(G)
    dX/dt = -p2 X + p3 I
    dI/dt = -n I + u / V1

p2, p3, n, V1 after Fisher (1991) / Furler et al. (1985) (p2 = 0.028344 /min, p3 = 5.035e-5
L/(mU min^2), n = 5/54 /min, V1 = 12 L); the glucose effectiveness p1 = 0.02 /min and G0 = 280
mg/dL (the glucose the patient settles at with no insulin: the liver's production over p1) are
chosen for a type-1 patient. Renal excretion above 180 mg/dL, 0.003 /min times the excess
(Hovorka et al. 2004's renal clearance, its threshold smoothed over ~5 mg/dL), is what the
practitioner does not model. His model: the minimal model without the kidneys, the insulin
sensitivity S_I = p3 / p2 30 % low (p3 * 0.7), linearised at the basal steady state (G = 110
mg/dL, the basal rate that holds it). From 250 mg/dL to 110 mg/dL over 100 steps (500 min);
the soft bound G >= 70 mg/dL is hypoglycaemia (the last
test start, after an oversized bolus, dips below it whatever the controller does).
"""
from __future__ import annotations

import numpy as np
import torch

from mpc import DynamicsModel, MPCSettings, linearize_at, rk4
from mpc.experiment import Scenario

DT, STEPS, HORIZON = 5.0, 100, 30                       # min; 30 steps = 2.5 h of insulin action
G_SET = 110.0
TRUE = dict(p1=0.02, G0=280.0, p2=0.028344, p3=5.035e-5, n=5.0 / 54.0, V1=12.0, k_renal=0.003, G_renal=180.0)
PRACTITIONER = dict(TRUE, p3=0.7 * TRUE["p3"], k_renal=0.0)
U_MAX = 100.0                                           # mU/min, 6 U/h


def glucose_rhs(x, u, p):
    G, X, I = x[..., 0], x[..., 1], x[..., 2]
    renal = p["k_renal"] * 5.0 * torch.nn.functional.softplus((G - p["G_renal"]) / 5.0)
    dG = -p["p1"] * (G - p["G0"]) - X * G - renal
    dX = -p["p2"] * X + p["p3"] * I
    dI = -p["n"] * I + u[..., 0] / p["V1"]
    return torch.stack([dG, dX, dI], dim=-1)


def basal(p, G=G_SET):
    """The steady state at glucose G and the insulin rate that holds it (the renal term is ~0 at 110)."""
    X = p["p1"] * (p["G0"] - G) / G
    I = p["p2"] * X / p["p3"]
    return np.array([G, X, I]), np.array([p["n"] * I * p["V1"]])


class Glucose(DynamicsModel):
    """Bergman's minimal model with renal excretion, RK4 with 5 substeps of 1 min."""

    n_x, n_u = 3, 1
    dt = DT

    def stage(self, x, u, ctx=None):
        return rk4(lambda a, b: glucose_rhs(a, b, TRUE), x, u, DT, 5)


def glucose() -> Scenario:
    x_b, u_b = basal(TRUE)                                # [110, 0.0309, 17.4], 19.3 mU/min (1.16 U/h)
    nominal = linearize_at(lambda x, u: glucose_rhs(x, u, PRACTITIONER), x_b, u_b, dt=DT)
    settings = MPCSettings(horizon=HORIZON, Q=np.diag([1e-2, 0.0, 0.0]), R=np.array([[1e-3]]),
                           u_ref=u_b, u_min=0.0, u_max=U_MAX,
                           x_min=[70.0, -np.inf, 0.0], x_max=[np.inf, np.inf, np.inf])
    Xb, Ib = x_b[1], x_b[2]
    return Scenario(name="glucose", description="type-1 glucose regulation, Bergman minimal model against "
                    "its linearisation with S_I 30 % low and no renal excretion",
                    plant=Glucose(), nominal=nominal, settings=settings,
                    x0=np.array([250.0, Xb, Ib]), reference=x_b, steps=STEPS, dt=DT,
                    B_n=torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]], dtype=torch.float64),
                    B_z=torch.eye(4, dtype=torch.float64),
                    train_x0=[np.array([200.0, 0.5 * Xb, 0.5 * Ib]), np.array([300.0, Xb, Ib]),
                              np.array([160.0, 1.5 * Xb, 2.0 * Ib])],
                    test_x0=[np.array([280.0, 0.0, 0.0]), np.array([180.0, Xb, Ib]),
                             np.array([230.0, 0.7 * Xb, 1.5 * Ib]), np.array([140.0, 2.0 * Xb, 3.0 * Ib]),
                             np.array([150.0, 3.0 * Xb, 4.0 * Ib])],        # after an oversized bolus: a hypo no u >= 0 avoids
                    state_names=("glucose", "insulin action", "insulin"), input_names=("insulin rate",),
                    state_range=[300.0, 0.1, 60.0])
