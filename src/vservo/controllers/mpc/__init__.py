"""Model predictive visual servoing: predicted image trajectories under the QP's constraint objects.

The package: ``models`` (the prediction models), ``task_map`` (the task's features of the predicted
points), ``rows`` (the constraints split into boxes and stage rows), ``sqp`` (the Gauss–Newton SQP),
``damper`` (the soft rows as velocity dampers), ``nlp`` (the ``casadi.nlpsol`` path), ``rates`` (the
input-rate rows) and ``controller`` (the ``mpc`` controller).

Each control step solves, over the inputs ``U = (u_0 … u_{N-1})`` held over prediction periods of
``Tp = period_steps·dt`` (q̇ for an arm, the camera twist for the free camera)::

    minimise  Σ_{k=1}^{N-1} Tp‖s_k − r_k‖² + w_T‖s_N − r_N‖² + Σ_{k=0}^{N-1} Tp·r‖u_k‖²
    s.t.      every constraint of vservo.constraints at every stage k = 1 … N
              (``expr(q_k, u_{k-1}, {"xy": s_k, "depth": Z_k})``), the velocity boxes on every u_k,
              the acceleration and jerk rows on the changes of u (``rates``)

with ``s`` the task's features (``[task] features``): the normalised image points, or their polar
coordinates or the point set's moments computed from the predicted points (``task_map.TaskMap``, with
their Jacobian chained onto the points'), so the prediction and the image rows are those of the points
whatever the task, and on ``polar`` or ``moments`` a turn about the optical axis is a straight line in
the cost. Those tasks need ``solver = "sqp"`` (the nlpsol paths track the points only).

Saturation (``scale_task``; ``auto``: on for the polar and moments tasks): the reference ``r_k`` then
follows the classic law's path as the robot can (``MPC.task_progress``): along the same straight line in
task space, at a rate the velocity and acceleration limits allow, stage by stage as the inputs are held.
An exponential decay faster than the limits give leaves residuals that only a detour lowers (1.22 m of
lateral camera path on a polar turn by 3 rad under the standard suite's limits; 0.000 m scaled).

Look-ahead (``horizon_s``, default 1 s; the run metric ``lookahead_s`` = N·Tp): with ``period_steps = 0``
(the default) each of the ``horizon`` (N = 10) inputs is held for the fewest whole control periods that
look ``horizon_s`` ahead, Tp = ceil(horizon_s / (N dt))·dt (move blocking: 10 × 0.1 s at 100 Hz), so the
QP keeps N·nv unknowns whatever the look-ahead; ``period_steps > 0`` sets Tp directly. The default is
shortened to a problem's shorter ``sim.t_max``; a ``horizon_s`` given beyond it is refused. Only the first
control period of the plan is executed, so under move blocking (Tp > dt) the soft image rows of stage 1
(visibility, retreat, view angle) are evaluated at the end of that period, ``q_0 + dt u_0`` (arm global
model, ``PredictionModel.first_period_rows``), and, with the damper, damped against their value now
(``SqpSolver._stage_bounds``): at a block's end alone, a camera path that bends within the block passed
the retreat bound in the periods executed while every plan met it at the block's end. The first command
under a gain λ is ``(1 − exp(−λ Tp))/Tp`` times the classic law's direction: 0.95 λ at λ = 1/s, Tp = 0.1 s
(at most 1/Tp); a fast gain wants a shorter ``horizon_s`` or ``period_steps = 1``.

Prediction models (``model``):

- ``global``: the target points in the camera frame are rebuilt each step from the measured
  features and the controller's depths, ``P_c0 = Z (x, y, 1)``; an arm moves them through its CasADi
  kinematics (``c0Mck = oMc(q_0)⁻¹ oMc(q_k)``, ``q_{k+1} = q_k + Tp u_k``), the free camera
  through the exact SE(3) exponential; then the full perspective projection. The free camera's inputs
  (``free_inputs``): by default (``chart``) the rates of its exponential coordinates about the pose now,
  ``c0Mck = Exp(q_k)``, ``q_0 = 0``, ``q_{k+1} = q_k + Tp u_k`` (``free_chart.FreeChart``): a six-joint arm,
  whose first input is the camera's twist itself and whose QP has the arm's banded structure; ``twists``
  chains the body twist of every stage, ``c0Mck = Exp(Tp u_0) … Exp(Tp u_(k-1))``.
- ``local``: the interaction matrix (and the camera Jacobian) of the current step frozen over the
  horizon: ``s_{k+1} = s_k + Tp L J u_k``, ``Z_{k+1} = Z_k + Tp Ż(u_k)``.

The reference (``reference``): by default (``pose``) the horizon tracks the image of the camera moving to the
goal as ``pbvs`` would, a fraction ``1 − exp(−gain·k Tp)`` of the way at stage k, its centre on the straight
line and its orientation on the geodesic, both poses estimated from the image (PnP), the points' centroid kept
on the straight image line (``pose_path.PosePath``). The points' error has stationary points away from the
goal (the π turn about the optical axis, large 3-D rotations: ``controllers.rotation_rows``) that a reference
along the straight image line stops at, however far the horizon looks; the pose path has none. Measured on
this machine (one run each, the standard suite's limits): ``seed/rotz-180`` on the points converges with
0.000 m of camera path (2.2 m along the image line), and on ``benchmarks/large_rotations.py`` mpc converges on
12/12 (1/12 along the image line). ``reference = "image"`` is the straight image line below.

One meaning of ``gain`` (docs/conventions.md): along the image line the horizon tracks ``r_k = s* + e·exp(−gain·k Tp)``,
``e`` the image error now, so that while no constraint is active the error decays as
``e(0)·exp(−gain·t)``, as with the classic laws, and the first command is the classic law's
(``−(1 − exp(−gain·Tp))/Tp · (L J)⁺ e``). The error costs ``Tp`` per stage, the last stage
``w_T = terminal_weight / (2 gain)`` (the cost-to-go of an error decaying at ``gain``), and the
input ``r = input_weight · 1e-3 · σ²`` with σ the smallest leading singular value of ``L J``: a
regularisation that only picks the least motion among equal image paths (redundant arms).

The robot's limits (``problem.actuator_limits``): velocity boxes on every stage (the constraint
objects), and the change of u bounded by the acceleration and, where given, the jerk limits over
the whole horizon, from the two commands last sent (``rates``). A joint beyond its margin is asked
to come back at the recovery rate, but at each stage no faster than the rate rows allow from those
commands (``InputRates.extremes``, given to the joint rows as stage parameters): the joint rows and
the rate rows are feasible together, and the return ramps up. Latency
(``problem.plant.latency_steps`` = d, with ``latency_compensation``): the controller keeps the
commands it sent, and the prediction starts from the image moved forward by the last d of them (the
joint configuration it gets is current; the image is d periods old).

Solvers (``solver``):

- ``sqp`` (default): a Gauss–Newton SQP written here. CasADi builds the prediction and every
  constraint row with their Jacobians, generated as C and compiled (``vservo.mpc_codegen``, cached
  on disk by the problem's structure); each iteration is one small dense QP (``qp_solver``, any backend
  of ``vservo.qpsolve``: DAQP by
  default). ``rti = true`` makes one iteration per control step from the shifted previous solution
  (real-time iteration, as acados does); otherwise it iterates to convergence (``max_iter``, ``tol``).
  ``qp_form`` chooses how that QP is solved:

  - ``banded`` (default): for the arm models, the free camera in its chart and the local model, the
    condensed Hessian is
    ``Cᵀ blockdiag(H_k) C + r I`` (C the cumulative sum over the stages), block tridiagonal in the
    summed inputs, so it is factorised as a band in O(N) (``banded.BandedHessian``) and the QP solved
    by Goldfarb and Idnani's dual active set over that factor (``banded.solve_dual_active_set``); the
    stage rows are condensed straight from the arm model's stage form, and the Gauss–Newton blocks
    come from suffix sums, so nothing in the step grows faster than the N·m × N·nv row matrix. The
    dual active set starts from the last QP's active set (a plan whose rows stay active from step to step
    costs one Schur complement, not one iteration per row); the dense ``qp_solver`` (DAQP) takes over when
    there is no such start and the last QP had more than ``BANDED_ACTIVE_LIMIT`` active constraints, when
    the dual active set hands over (iteration or active-set cap, an ill-conditioned active set; its warm
    start then rests for ``sqp.WARM_COOLDOWN`` QPs), for the relaxed QPs (a slack couples every stage) and
    for the free camera's chained twists (``free_inputs = "twists"``: their sensitivities multiply from stage to stage,
    and the condensed Hessian has no band). The QP is the same: the commands agree with ``condensed`` to
    1e-8 (to 1e-6 on the free camera's border turn, ``tests/test_mpc_banded.py``).
  - ``condensed``: the same QP with its dense Hessian, to ``qp_solver``; O(N³).
  - ``sparse``: the QP in stage form (states and inputs, the dynamics as equality rows; its size
    linear in N), its variables stage by stage, to ``piqp-native`` by default (PIQP set up once per
    sparsity pattern, its multistage KKT solver factorising the block-banded KKT matrix in O(N)) or a
    qpsolvers backend (piqp, clarabel, osqp, qpalm), which rebuilds the problem at every call. Measured
    with ``benchmarks/mpc_routes.py --record-with mpc`` on ``seed/rotz-90`` (the free camera, rti, the ibvs
    step's multiples at N = 10, 20, 40): the banded route 8.8×, 9.2×, 10.4× in the chart (15.8× at N = 40
    along the image line, its retreat row active at every stage), the stage form 24×, 31×, 46× (twists:
    35×, 51×, 84×), the condensed DAQP 10×, 13×, 31× (twists: 14×, 20×, 48×); README, "The free camera's MPC
    at longer horizons".

  ``benchmarks/mpc_routes.py`` measures the routes side by side (and CasADi's HPIPM, whose BLASFEO is
  the generic C build here: milliseconds per QP at these sizes). Jerk rows that the acceleration rows
  imply are left out of the hard QP (``InputRates.needed``). The step runs BLAS on one thread
  (``single_thread_blas``): OpenBLAS's threads on the condensed products made the step time jump
  about 10x between N = 10 and 20 on a loaded machine.
- ``ipopt`` and ``sqpmethod`` (CasADi's own SQP with a conic backend ``qp_solver``: qpOASES by
  default, OSQP, DAQP or qrqp): CasADi's ``nlpsol`` on the same NLP, from the shifted solution
  (sqpmethod also from the shifted multipliers; ipopt starts cold, its warm starts did not pay).
  The cost is multiplied by a per-step factor that gives its Hessian a unit mean diagonal on the
  frozen model (in normalised image units it is O(1e-3): absolute tolerances and an identity
  initial Hessian would be meaningless), and both solvers get the Gauss–Newton Hessian of the
  residuals as ``hess_lag`` (the exact Hessian is indefinite away from the optimum and needs the
  kinematics' second derivatives). Their functions (cost and rows with derivatives, the Hessian)
  are MX graphs over one stage's SX function, compiled and cached like the ``sqp`` path's. When the
  iteration limit is hit (or the step vanishes), the last iterate is used only if it is finite,
  within every bound and lowers the cost of the warm start (``StepInfo.extra["inexact"]``).

Missing features (docs/perception.md): the cost covers only the features of the frame (``state.index``).
The models still predict every target point, the missing ones placed where the rigid pose fitted to
the usable points (Kabsch, on ``problem.target_points``) puts them, so the structure, the compiled
code and the visibility and retreat rows stay those of n points; the missing features' residuals
weigh zero (``Weights.feature``, an NLP parameter on the nlpsol paths).

Feasibility as for ``qp``: the hard problem first; when it is infeasible, the soft constraints
(visibility, retreat) get one slack each over the whole horizon, the rate rows kept hard; only when
that is infeasible too do the rate rows get one more slack, in mrad/s (the nlpsol paths keep them
hard) (``unit·s``, penalty
``slack_weight·(s² + s)``) and ``StepInfo.relaxed`` records by how much each row is exceeded. (The
nlpsol paths keep two NLPs, without and with the slacks; after a step that needed slack the soft
one goes first, since its ℓ1 penalty is exact and an NLP solver is slow to prove infeasibility.) A
failure of the solver commands zero velocity with ``StepInfo(failed=True)``; nothing raises.

Under acceleration rows the visibility and retreat rows are velocity dampers from the second stage
on, as the ``qp``'s (``damper_time_s``, 0.2 s; ``damper.SoftDamper``): ``g_k + τ (g_k − g_{k−1})`` within
the bounds, τ = damper_time_s / Tp, so a feature or the mean depth approaches its bound at most at
room / damper_time_s. A horizon of 10 × 10 ms (the former default) is shorter than braking a 1.5 rad/s
rotation at 6 rad/s² takes (0.25 s); bounding each stage alone let the bound be reached at a speed the
rate rows, kept hard before any slack, could not stop from, and the soft rows gave way (3–5 mm of
retreat on the standard suite's free-camera rotations). Under move blocking the stages' damper starts a
block later, so stage 1 (at the end of the first control period) is damped against the rows' value now
with τ₁ = damper_time_s / dt (above).
"""

from __future__ import annotations

from .controller import MPC, SQP_DEFAULT_QP, SQPMETHOD_QP_SOLVERS
from .local_model import Local
from .models import ArmGlobal, FreeGlobal, Prediction, PredictionModel, StageRows
from .sqp import Weights

__all__ = ["MPC", "SQPMETHOD_QP_SOLVERS", "SQP_DEFAULT_QP", "ArmGlobal", "FreeGlobal", "Local", "Prediction",
           "PredictionModel", "StageRows", "Weights"]
