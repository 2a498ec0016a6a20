"""Prose shared by the HTML and Markdown reports."""

HOW_TO_READ = (
    "Every problem was run with every controller in a closed loop on the problem's plant (docs/plant.md: in the "
    "standard suite the 'clip' actuator under the robot's own velocity and acceleration limits) and its "
    "perception (docs/perception.md), and judged by the metrics of docs/metrics.md. "
    "A run succeeds when every feature ends within the problem's tolerance of its goal and no [limits] bound "
    "(image margin, camera retreat, joint limits less the margin) was violated on the way; a run that converged "
    "but violated a bound is listed with status 'converged' and success 'no'. "
    "The summary ranks controllers by success rate and by shifted geometric means of the time to converge and "
    "of the per-step compute time, each divided by the best controller's (1.00 = best, 2.00 = twice as slow). "
    "Each problem links a 3D replay of every run (the arm, the camera's viewing pyramid, the target and the "
    "camera's path, with a time slider) and animates the image plane, the controllers side by side. "
    "The figures of each problem overlay the controllers, each in its own colour and line style: the feature "
    "paths in the image "
    "(start o, goal x, the grey band is the image margin the features must stay out of), the largest feature "
    "error against time (log scale), the camera's 3D path and its retreat along the optical axis (dashed: the "
    "bound), the camera twist, and for arms each joint against its limits (solid) and the limits less the "
    "margin (dashed)."
)

KNOWN_LIMITATIONS = (
    "The standard suite's plant is kinematic: the command, once the actuator has clipped it to the robot's "
    "limits, is integrated exactly, with no dynamics or collision checking (the arm may pass through the "
    "target or the table); the MuJoCo twin (`vservo twin-report`) adds rigid-body dynamics, a lagging "
    "velocity loop and rendered images.",
    "Step times come from a separate single-process pass after the runs, as `vservo bench` measures them: "
    "every controller of a problem steps through the same states (recorded along an ibvs run), in turns, "
    "three times, timed in CPU time (a step is not charged the wait for a core of a busy machine); the "
    "tables give the median and the spread of the three passes. They are times on those "
    "states, not on each controller's own trajectory, and the metadata says whether other processes loaded "
    "the machine meanwhile (absolute times then run high; the ratios hold better). The closed-loop step "
    "times, measured beside parallel runs, stay in results.csv (step_time_us_*).",
    "Results are kept in results.sqlite, one row per run, keyed by problem content, controller, full "
    "parameter set and a fingerprint of the vservo code; a report built from an older cache would be "
    "regenerated, not reused.",
    "Every controller's `gain` is the rate at which the image error decays while no constraint is active "
    "(the mpc tracks e(0)·exp(-gain t) over its horizon), so times to converge compare like for like.",
    "Time to converge of a run that did not succeed counts as a penalty (a multiple of the problem's t_max), "
    "so the normalised time mixes speed and reliability, as in qpbenchmark.",
    "Features are points with known correspondences; most targets are planar squares. Depth is the true "
    "depth unless a problem's sim.depth says otherwise.",
    "The Monte-Carlo set is small (tens of starts), enough to compare controllers, not to estimate "
    "success probabilities precisely.",
)
