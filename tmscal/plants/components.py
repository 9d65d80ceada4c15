"""Component relations of a coolant circuit, written once for floats, numpy arrays and CasADi symbols.

Heat exchangers follow the effectiveness-NTU method (checked against the ``ht`` package);
hydraulics use quadratic resistances ``Δp = R·Q²`` (turbulent flow), written as conductances
``K = 1/√R`` so that parallel branches add (``Q_i = K_i·√Δp``) and series resistances add.
Every relation is explicit, so a circuit's flows are closed-form in pump speeds and valve
positions. Units: flows ``Q`` in l/min, pressures in kPa, ``R`` in kPa/(l/min)², heat
capacity rates and conductances in W/K, heat in W, temperatures in degC.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

ARRANGEMENTS = ("counterflow", "crossflow approximate", "boiler")


# --- heat exchangers ---------------------------------------------------------------------
def effectiveness(ntu, cr, arrangement: str):
    """Heat-exchanger effectiveness ``ε(NTU, Cr)``.

    Parameters
    ----------
    ntu : float or casadi symbol
        Number of transfer units ``UA / C_min`` (> 0).
    cr : float or casadi symbol
        Capacity-rate ratio ``C_min / C_max`` in (0, 1]; ignored for ``"boiler"``.
    arrangement : {"counterflow", "crossflow approximate", "boiler"}
        ``"crossflow approximate"`` is single-pass crossflow with both fluids unmixed
        (``ht``'s approximate formula); ``"boiler"`` is one side at constant temperature
        (an evaporating refrigerant, or a solid lumped at one temperature): ``1 − exp(−NTU)``.
    """
    if arrangement == "boiler":
        return -ca.expm1(-ntu)
    if arrangement == "counterflow":
        # The closed form is 0/0 at Cr = 1 (limit NTU/(1+NTU)); capping Cr just below 1 keeps one
        # smooth expression, accurate to about 1e-9.
        c = ca.fmin(cr, 1 - 1e-6)
        e = ca.exp(-ntu * (1 - c))
        return (1 - e) / (1 - c * e)
    if arrangement == "crossflow approximate":
        return 1 - ca.exp(ntu**0.22 / cr * ca.expm1(-cr * ntu**0.78))
    raise ValueError(f"arrangement {arrangement!r} is not one of {ARRANGEMENTS}")


def exchanger_heat(C_hot, C_cold, UA, T_hot_in, T_cold_in, arrangement: str):
    """Heat (W) from the hot to the cold stream, ``ε·C_min·(T_hot_in − T_cold_in)``.

    Negative when the "hot" stream is the colder one: the relation is symmetric.
    """
    c_min, c_max = ca.fmin(C_hot, C_cold), ca.fmax(C_hot, C_cold)
    return effectiveness(UA / c_min, c_min / c_max, arrangement) * c_min * (T_hot_in - T_cold_in)


def solid_to_coolant(UA, C, T_solid, T_in):
    """Heat (W) from a solid lumped at ``T_solid`` into coolant of capacity rate ``C`` entering at ``T_in``."""
    return effectiveness(UA / C, 0.0, "boiler") * C * (T_solid - T_in)


def radiator_UA(m_air, hA_cool, hA_air0, m_air0, n_air):
    """Overall conductance (W/K) of a radiator: coolant-side and air-side films in series.

    The coolant side (laminar flat tubes) is constant; the air side scales as
    ``hA_air0·(m_air/m_air0)^n_air`` (louvered fins).
    """
    hA_air = hA_air0 * (m_air / m_air0) ** n_air
    return 1 / (1 / hA_cool + 1 / hA_air)


def film_UA(m_cool, m_air, hA_cool0, m_cool0, n_cool, hA_air0, m_air0, n_air):
    """Overall conductance (W/K) of a radiator whose two films both depend on their flows.

    Coolant side ``hA_cool0·(m_cool/m_cool0)^n_cool`` (turbulent tube flow, ``n_cool`` ≈ 0.8),
    air side ``hA_air0·(m_air/m_air0)^n_air`` (louvered fins, ``n_air`` ≈ 0.5), in series.
    """
    hA_c = hA_cool0 * (m_cool / m_cool0) ** n_cool
    hA_a = hA_air0 * (m_air / m_air0) ** n_air
    return 1 / (1 / hA_c + 1 / hA_a)


def radiator(C_cool, C_air, UA, T_cool_in, T_air_in):
    """A crossflow radiator (both fluids unmixed) by effectiveness-NTU.

    Parameters
    ----------
    C_cool, C_air : capacity rates (W/K) of the coolant and of the air.
    UA : overall conductance (W/K).
    T_cool_in, T_air_in : inlet temperatures (degC).

    Returns
    -------
    Q : heat from the coolant to the air (W).
    T_air_out : the air's outlet temperature (degC), which the next core in the air path sees.
    """
    Q = exchanger_heat(C_cool, C_air, UA, T_cool_in, T_air_in, "crossflow approximate")
    return Q, T_air_in + Q / C_air


def air_mass_flow(v_kmh, T_amb, area, k_ram, v_fan):
    """Air mass flow (kg/s) through the front radiator: ram air plus a fan at constant speed.

    ``k_ram`` is the fraction of vehicle speed reaching the core face (grille and shutter
    losses), ``v_fan`` the core-face velocity (m/s) the fan adds; air density from the ideal
    gas law at 101.325 kPa.
    """
    rho_air = 101325.0 / (287.05 * (T_amb + 273.15))
    return rho_air * area * (k_ram * v_kmh / 3.6 + v_fan)


def chiller_heat(C, UA, T_in, T_evap):
    """Heat (W) the refrigerant evaporating at ``T_evap`` takes from coolant entering at ``T_in``."""
    return effectiveness(UA / C, 0.0, "boiler") * C * (T_in - T_evap)


# --- hydraulics --------------------------------------------------------------------------
def valve_port(x, kvs, leak):
    """Conductance ((l/min)/√kPa) of a valve port opened to ``x`` in [0, 1].

    Linear characteristic with a leak: ``kvs·(leak + (1 − leak)·x)``; the port's resistance
    ``1/K²`` rises steeply as it closes.
    """
    return kvs * (leak + (1 - leak) * x)


def branch(R_fixed, K_valve):
    """Conductance of a fixed resistance ``R_fixed`` in series with a valve port of conductance ``K_valve``."""
    return 1 / ca.sqrt(R_fixed + 1 / K_valve**2)


def three_way(x, kvs, leak, R_a, R_b):
    """A 3-way valve at ``x`` sending flow to branch a (``x = 1``) or branch b (``x = 0``).

    Returns
    -------
    share_a : the fraction of the flow through branch a.
    R : the resistance of the valve with both branches, kPa/(l/min)².
    """
    K_a = branch(R_a, valve_port(x, kvs, leak))
    K_b = branch(R_b, valve_port(1 - x, kvs, leak))
    return K_a / (K_a + K_b), 1 / (K_a + K_b) ** 2


def pump_flow(n, n_max, dp0, a2, R_loop):
    """Flow (l/min) of a pump at speed ``n`` against a loop of resistance ``R_loop``.

    Pump curve by the affinity laws, ``Δp = dp0·(n/n_max)² − a2·Q²``; equating it with
    ``R_loop·Q²`` gives ``Q = (n/n_max)·√(dp0 / (a2 + R_loop))``.
    """
    return n / n_max * ca.sqrt(dp0 / (a2 + R_loop))


def pump_power(n, n_max, Q, dp, eta, P_idle):
    """Electrical power (kW) of a pump delivering ``Q`` (l/min) at ``dp`` (kPa).

    Hydraulic power over the wire-to-water efficiency ``eta``, plus motor and electronics
    losses ``P_idle`` (kW) at full speed, proportional to speed.
    """
    return dp * Q / 60.0 / eta / 1000.0 + P_idle * n / n_max


def pump_curve_flow(n, n_max, dp0, a1, a2, R_loop):
    """Flow (l/min) of a pump with the head curve ``Δp = dp0·s² + a1·s·Q − a2·Q²`` (``s = n/n_max``)
    against a loop ``Δp = R_loop·Q²``: the positive root of ``(a2 + R)·Q² − a1·s·Q − dp0·s² = 0``,
    ``Q = s·(a1 + √(a1² + 4·(a2 + R)·dp0)) / (2·(a2 + R))`` (proportional to speed, the affinity law).
    """
    c = a2 + R_loop
    return n / n_max * (a1 + ca.sqrt(a1**2 + 4 * c * dp0)) / (2 * c)


def bep_efficiency(phi, phi_bep, eta_max, width, eta_min):
    """Efficiency of a turbomachine against its flow coefficient ``phi``: a parabola around the
    best-efficiency point ``phi_bep`` (``eta_max``, falling to zero ``width·phi_bep`` away),
    smoothly floored at ``eta_min`` (``eta_min + softplus``, so it stays differentiable)."""
    eta = eta_max * (1 - ((phi - phi_bep) / (width * phi_bep)) ** 2)
    k = 50.0
    return eta_min + ca.log1p(ca.exp(k * (eta - eta_min))) / k


def fan_isentropic_power(m_air, T_inlet, dp, p_in, eta, c_air=1006.0, gamma=1.4):
    """Fan shaft power (W), seed eqs. (S11)–(S12).

    ``Δh_s = c_air·T_inlet·(PR^((γ−1)/γ) − 1)`` with ``PR = (p_in + dp)/p_in`` and
    ``Ẇ = ṁ_air·Δh_s/η``. ``T_inlet`` in degC (converted to K), ``dp`` and ``p_in`` in one
    pressure unit.
    """
    pr = (p_in + dp) / p_in
    return m_air * c_air * (T_inlet + 273.15) * (pr ** ((gamma - 1) / gamma) - 1) / eta


def pump_shaft_power(m_liquid, dp_kPa, rho, eta):
    """Pump shaft power (W), seed eqs. (S13)–(S14): ``Δh = Δp/ρ``, ``Ẇ = ṁ·Δh/η`` (Δp in kPa)."""
    return m_liquid * 1000.0 * dp_kPa / rho / eta


def quadratic_resistance(flows, dps):
    """The ``R`` of ``Δp = R·Q²`` that fits a pressure-drop table best (least squares through the origin).

    Parameters
    ----------
    flows, dps : array_like, shape (n,)
        The table: flow (l/min) and pressure drop (kPa) at each row.
    """
    q2 = np.asarray(flows, dtype=float) ** 2
    return float(np.dot(q2, np.asarray(dps, dtype=float)) / np.dot(q2, q2))


def parallel(*R):
    """Resistance (kPa/(l/min)²) of quadratic resistances in parallel, and each branch's share of the flow.

    Conductances ``K = 1/√R`` add; branch ``i`` takes ``K_i / ΣK`` of the flow.
    """
    K = [1 / ca.sqrt(r) for r in R]
    total = sum(K)
    return 1 / total**2, [k / total for k in K]


# --- heat sources --------------------------------------------------------------------------
def motor_loss(P_trac, v_kmh, c0, cv, cP):
    """Electric-machine loss (kW): no-load ``c0``, iron ``cv·v``, copper ``cP·P_trac²``.

    ``P_trac`` is the shaft power (kW), negative when regenerating; losses are positive either way.
    """
    return c0 + cv * v_kmh + cP * P_trac**2


def inverter_loss(P_trac, e0, eP):
    """Inverter loss (kW): switching and gate drive ``e0``, conduction ``eP·P_trac²``."""
    return e0 + eP * P_trac**2


def pack_resistance(T, R25, alpha):
    """Battery pack resistance (Ω) at cell temperature ``T``: ``R25·(1 + alpha·(25 − T))``."""
    return R25 * (1 + alpha * (25.0 - T))


# --- look-up tables ----------------------------------------------------------------------
class Table2D:
    """A look-up table ``z(x, y)`` on a rectangular grid with bilinear interpolation.

    Queries outside the grid are clamped to its edges (a calibration table is not
    extrapolated). Numpy only: tables feed the measured disturbances, not the CasADi model.

    Parameters
    ----------
    x : array_like, shape (n_x,)
        Increasing grid of the first argument.
    y : array_like, shape (n_y,)
        Increasing grid of the second argument.
    z : array_like, shape (n_x, n_y)
        Table values.
    """

    def __init__(self, x, y, z):
        self.x, self.y, self.z = (np.asarray(a, dtype=float) for a in (x, y, z))
        if self.z.shape != (self.x.size, self.y.size):
            raise ValueError(f"table of shape {self.z.shape} does not match the grids ({self.x.size}, {self.y.size})")
        if np.any(np.diff(self.x) <= 0) or np.any(np.diff(self.y) <= 0):
            raise ValueError("table grids must be strictly increasing")

    def __call__(self, xq, yq):
        """Bilinear interpolation at ``(xq, yq)`` (arrays of one shape); returns that shape."""
        xq, yq = np.broadcast_arrays(np.asarray(xq, dtype=float), np.asarray(yq, dtype=float))
        xc = np.clip(xq, self.x[0], self.x[-1])
        yc = np.clip(yq, self.y[0], self.y[-1])
        i = np.clip(np.searchsorted(self.x, xc, side="right") - 1, 0, self.x.size - 2)
        j = np.clip(np.searchsorted(self.y, yc, side="right") - 1, 0, self.y.size - 2)
        tx = (xc - self.x[i]) / (self.x[i + 1] - self.x[i])
        ty = (yc - self.y[j]) / (self.y[j + 1] - self.y[j])
        z = self.z
        return ((1 - tx) * (1 - ty) * z[i, j] + tx * (1 - ty) * z[i + 1, j]
                + (1 - tx) * ty * z[i, j + 1] + tx * ty * z[i + 1, j + 1])

    @classmethod
    def sample(cls, fn, x, y) -> "Table2D":
        """The table of ``fn(x_i, y_j)`` on the grid (a calibration from a model or a bench)."""
        X, Y = np.meshgrid(np.asarray(x, dtype=float), np.asarray(y, dtype=float), indexing="ij")
        return cls(x, y, fn(X, Y))
