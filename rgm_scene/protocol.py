"""Names and thresholds of the 3DMatch / 3DLoMatch protocol (light to import: no numpy, no torch)."""

SPLITS = ("3DMatch", "3DLoMatch", "Synth3DMatch", "Synth3DLoMatch")
# "+icp": the same method refined by point-to-plane ICP (beyond the paper). A refined run has its
# own label everywhere (rows, tables, est.log folders), so its figures never mix with the paper's.
METHODS = ("rgm", "fpfh", "rgm+icp", "fpfh+icp")

IR_THRESHOLD = 0.10       # metres: a correspondence is an inlier closer than this under T_gt
FMR_THRESHOLD = 0.05      # inlier ratio above which a pair counts for FMR
RR_THRESHOLD = 0.2        # metres: official gt.info RMSE of a successful registration


def split_method(method: str):
    """('rgm' | 'fpfh', 'none' | 'icp') of a METHODS label, e.g. 'rgm+icp' -> ('rgm', 'icp')."""
    if method not in METHODS:
        raise ValueError(f"unknown method '{method}' (choose from {', '.join(METHODS)})")
    base, _, refine = method.partition("+")
    return base, refine or "none"
