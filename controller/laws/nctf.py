"""CM NCTF and AR-CM NCTF control laws (section 3.1, Fig. 2; eq. 2-3 linearised).

    e = xr - x,  e' = D{e},  e'' = D{e'}            D(z) of eq. 3, Td = design.td_s
    u_p1 = e' - N(e)                                NCT:   N(e)  = -sign(e)  h(|e|)
    u_p2 = lambda (e'' - A(e'))                     delta: A(e') = -sign(e') g(|e'|)  (CM: 0)
    u_p  = u_p1 + u_p2
    i    = Kp u_p + Ki T sum_{j<=k} u_p[j]          Gc(z) = Kp + Ki T z/(z-1)
         (+ i_ff, the feedforward of controller.laws.feedforward, 0 unless switched on)
"""

from __future__ import annotations

from controller.laws.base import Law
from controller.laws.curves import OddCurve
from controller.laws.design_data import NctfDesign
from controller.laws.filters import FilteredDerivative


class NctfLaw(Law):
    """AR-CM NCTF (accel_reference=True, name "ar-cm") or CM NCTF ("cm").

    Anti-windup: conditional integration. Each step first forms the trial integral
    A + Ki T u_p; if the trial output Kp u_p + A_trial lies beyond +-current_limit_a
    *and* u_p pushes further into that limit, the integral keeps its previous value
    (it is never integrated in the saturating direction, but it may always unwind).
    Chosen over back-calculation because it needs no extra tuning gain, and the
    integral stays exactly what the unsaturated law would have had on entry to
    saturation, so leaving saturation is bumpless.

    Telemetry: u_p1 [m/s], u_p2 [m/s], integral [A] (the Ki T sum term).
    """

    def __init__(self, design: NctfDesign, period_s: float, current_limit_a: float,
                 accel_reference: bool) -> None:
        super().__init__(period_s, current_limit_a)
        self.name = "ar-cm" if accel_reference else "cm"
        self.accel_reference = bool(accel_reference)
        self.design = design
        self._nct = OddCurve(design.nct_e_m, design.nct_de_m_per_s)            # sign(e) h(|e|) = -N(e)
        self._delta = OddCurve(design.delta_de_m_per_s, design.delta_dde_m_per_s2)  # sign(e') g(|e'|) = -A(e')
        self._d1 = FilteredDerivative(period_s, design.td_s)
        self._d2 = FilteredDerivative(period_s, design.td_s)
        self._lambda_s = float(design.lambda_s) if accel_reference else 0.0
        self._kp = float(design.kp_a_s_per_m)
        self._ki_t = float(design.ki_a_per_m) * self.period_s
        self.e_m = 0.0
        self.de_m_per_s = 0.0
        self.dde_m_per_s2 = 0.0

    def reset(self, xr_m: float, x_m: float) -> None:
        e = xr_m - x_m
        self._d1.reset(e)      # e' starts at 0: at rest
        self._d2.reset(0.0)    # e'' starts at 0
        self.u_p1 = self.u_p2 = self.integral = 0.0
        self.e_m = e
        self.de_m_per_s = self.dde_m_per_s2 = 0.0

    def reference_jump(self, delta_m: float) -> None:
        self._d1.shift_input(delta_m)            # e jumps, e' and e'' do not

    def seed_current(self, current_a: float, xr_m: float, x_m: float) -> None:
        # at rest e' = e'' = 0, so i = Kp u_p + integral with u_p = -N(e): the integral
        # that gives current_a (within the clamp)
        lim = self.current_limit_a
        i = min(max(current_a, -lim), lim)
        self.integral = i - self._kp * self._nct(xr_m - x_m) - self.ff_a

    def step(self, xr_m: float, x_m: float) -> float:
        e = xr_m - x_m
        de = self._d1.step(e)                    # e'  = D{e}   (eq. 3)
        dde = self._d2.step(de)                  # e'' = D{e'}
        up1 = de + self._nct(e)                  # e' - N(e),  N(e) = -sign(e) h(|e|)
        lam = self._lambda_s
        up2 = lam * (dde + self._delta(de)) if lam != 0.0 else 0.0   # lambda (e'' - A(e'))
        up = up1 + up2
        kp_up = self._kp * up + self.ff_a        # feedforward rides with the P part (0.0 when off)
        integral = self.integral
        trial = integral + self._ki_t * up       # Ki T z/(z-1): this sample included
        i = kp_up + trial
        lim = self.current_limit_a
        if (i > lim and up > 0.0) or (i < -lim and up < 0.0):
            i = kp_up + integral                 # saturating: hold the integral
            self.at_limit = True                 # (the output then sits just inside the limit)
        else:
            integral = trial
            self.at_limit = False
        if i > lim:
            i = lim
            self.at_limit = True
        elif i < -lim:
            i = -lim
            self.at_limit = True
        self.integral = integral
        self.u_p1 = up1
        self.u_p2 = up2
        self.e_m = e
        self.de_m_per_s = de
        self.dde_m_per_s2 = dde
        return i
