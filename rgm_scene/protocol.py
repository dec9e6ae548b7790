"""Names and thresholds of the 3DMatch / 3DLoMatch protocol (light to import: no numpy, no torch)."""

SPLITS = ("3DMatch", "3DLoMatch", "Synth3DMatch", "Synth3DLoMatch")
# "+icp": the same method refined by point-to-plane ICP (beyond the paper). A refined run has its
# own label everywhere (rows, tables, est.log folders), so its figures never mix with the paper's.
METHODS = ("rgm", "fpfh", "rgm+icp", "fpfh+icp")
# "-sc2": the same correspondences with the SC2-PCR estimator instead of RANSAC (beyond the paper,
# rgm_scene.sc2): again its own label everywhere, e.g. rgm-sc2, rgm-sc2+icp. RANSAC adds nothing.
ESTIMATOR_SUFFIX = {"ransac": "", "sc2": "-sc2"}
# rgm-benchmark --rotate-about: the target turned uniformly over SO(3) | about its y axis (rgm_scene.rotation)
ROTATE_ABOUT = ("so3", "heading")

IR_THRESHOLD = 0.10       # metres: a correspondence is an inlier closer than this under T_gt
FMR_THRESHOLD = 0.05      # inlier ratio above which a pair counts for FMR
RR_THRESHOLD = 0.2        # metres: official gt.info RMSE of a successful registration


def method_label(method: str, estimator: str) -> str:
    """The label of a METHODS ``method`` run with ``estimator`` (ESTIMATOR_SUFFIX's keys), e.g.
    ('rgm+icp', 'sc2') -> 'rgm-sc2+icp'; a label that already names an estimator must agree."""
    if estimator not in ESTIMATOR_SUFFIX:
        raise ValueError(f"unknown estimator '{estimator}' (choose from {', '.join(ESTIMATOR_SUFFIX)})")
    base, refine = split_method(method)
    named = method_estimator(method)
    if named != "ransac" and named != estimator:
        raise ValueError(f"method '{method}' names the estimator {named}, not {estimator}")
    return base + ESTIMATOR_SUFFIX[estimator] + ("" if refine == "none" else "+" + refine)


def _parse(method: str):
    head, _, refine = method.partition("+")
    for est, suffix in ESTIMATOR_SUFFIX.items():
        if suffix and head.endswith(suffix):
            base = head[:-len(suffix)]
            if base + ("+" + refine if refine else "") in METHODS:
                return base, refine or "none", est
    if method not in METHODS:
        labels = METHODS + tuple(m.partition("+")[0] + s + ("+" + m.partition("+")[2] if "+" in m else "")
                                 for s in ESTIMATOR_SUFFIX.values() if s for m in METHODS)
        raise ValueError(f"unknown method '{method}' (choose from {', '.join(labels)})")
    return head, refine or "none", "ransac"


def split_method(method: str):
    """('rgm' | 'fpfh', 'none' | 'icp') of a METHODS label or of one with an estimator suffix,
    e.g. 'rgm+icp' -> ('rgm', 'icp'), 'rgm-sc2' -> ('rgm', 'none')."""
    base, refine, _ = _parse(method)
    return base, refine


def uses_checkpoint(method: str) -> bool:
    """Whether a run of ``method`` (a METHODS label, maybe with an estimator suffix) runs the network
    and so loads a checkpoint: the RGM methods do, the FPFH ones do not."""
    return split_method(method)[0] == "rgm"


def method_estimator(method: str) -> str:
    """The estimator a method label names: 'rgm-sc2+icp' -> 'sc2', 'rgm' -> 'ransac'."""
    return _parse(method)[2]
