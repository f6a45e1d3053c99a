"""A plain per-agent transcription of Yan, Guan and Tan (2010), for tests only.

Written the paper's way, with angles and trigonometry (eq. 10 to 18, Theorem 3), one agent
and one pair at a time, so that it shares no code and no vector algebra with
guidance.law. The degenerate-input guards are the same rules (docs/guidance-law.md).
"""

from __future__ import annotations

import math

import numpy as np

from guidance.law import LawParams

EPS = 1e-12


def reference_setpoints(q, q_tar, v_tar, obstacles, p: LawParams, rows=None) -> np.ndarray:  # noqa: ANN001
    """Setpoints (N, 2) agent by agent; with ``rows``, only those agents' rows (others 0)."""
    q = np.asarray(q, dtype=float)
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 5)
    n = len(q)
    out = np.zeros((n, 2))
    vt = math.hypot(v_tar[0], v_tar[1])
    theta_tar = math.atan2(v_tar[1], v_tar[0])
    for i in range(n) if rows is None else rows:
        # Obstacles: mu_k q_ao_k, and the lambda-weighted obstacle speed term.
        mu_q_ao = [0.0, 0.0]
        mus = []
        for ox, oy, ovx, ovy, rad in obstacles:
            ax, ay = ox - q[i][0], oy - q[i][1]
            d_ao = math.hypot(ax, ay)
            rho = max(d_ao - rad, p.rho_min)
            if rho <= p.rho0:
                if d_ao < EPS:  # at the centre: push along -x
                    ax, ay, d_ao = 1.0, 0.0, 1.0
                mu = p.xi2 / (rho * d_ao) * (1 / rho - 1 / p.rho0)
            else:
                mu = 0.0
                if d_ao < EPS:
                    ax, ay, d_ao = 1.0, 0.0, 1.0
            mu_q_ao[0] += mu * ax
            mu_q_ao[1] += mu * ay
            mus.append((mu, d_ao, math.atan2(ay, ax), math.hypot(ovx, ovy), math.atan2(ovy, ovx)))

        neighbours = [j for j in range(n) if j != i and math.dist(q[i], q[j]) < p.r]
        if neighbours:
            # eq. 18: u_i = -sum_j (1 - q_d/|q_ij|) q_ij/|q_ij|^2 - mu q_ao
            ux, uy = 0.0, 0.0
            for j in neighbours:
                qx, qy = q[i][0] - q[j][0], q[i][1] - q[j][1]
                d = math.hypot(qx, qy)
                if d < EPS:
                    qx, qy, d = (-1.0 if i < j else 1.0), 0.0, 1.0
                    d_eff = p.rho_min
                else:
                    d_eff = max(d, p.rho_min)
                ux -= (1 - p.q_d / d_eff) / d_eff * qx / d
                uy -= (1 - p.q_d / d_eff) / d_eff * qy / d
            ux -= mu_q_ao[0]
            uy -= mu_q_ao[1]
        else:
            atx, aty = q_tar[0] - q[i][0], q_tar[1] - q[i][1]
            d_at = math.hypot(atx, aty)
            gx, gy = p.xi1 * atx - mu_q_ao[0], p.xi1 * aty - mu_q_ao[1]
            if math.hypot(gx, gy) < EPS:
                ux, uy = float(v_tar[0]), float(v_tar[1])
            else:
                psi_bar = math.atan2(gy, gx)
                lam_v = 0.0
                for mu, d_ao, theta_ao, vo, theta_obs in mus:
                    lam = mu * d_ao / (p.xi1 * max(d_at, EPS))
                    lam_v += lam * vo * math.cos(theta_obs - theta_ao)
                # eq. 13
                v_i = math.sqrt((vt * math.cos(theta_tar - psi_bar) - lam_v + p.xi1 * d_at) ** 2
                                + vt**2 * math.sin(theta_tar - psi_bar) ** 2)
                # eq. 10
                if v_i != 0:
                    s = max(-1.0, min(1.0, vt * math.sin(theta_tar - psi_bar) / v_i))
                    theta_i = psi_bar + math.asin(s)
                else:
                    theta_i = theta_tar
                ux, uy = v_i * math.cos(theta_i), v_i * math.sin(theta_i)
        speed = math.hypot(ux, uy)
        if speed > p.v_max:  # Theorem 3
            ux, uy = p.v_max * ux / speed, p.v_max * uy / speed
        out[i] = (ux, uy)
    return out
