"""The SynthMatch object catalogue: procedural, seeded furniture and clutter.

Every builder takes a numpy Generator and returns an :class:`Item` in a local frame: x across the
front (centred), y from the back (y = 0, the side that goes against a wall) to the front (y =
depth), z up from the floor (z = 0). ``tops`` lists free horizontal surfaces (x0, x1, y0, y1, z)
where small objects may be put. Shapes are deliberately detailed where real rooms are (chair legs
and backs, drawer fronts and handles, books, leaves, radiator fins), because local geometry is what
point-cloud descriptors see.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np

from rgm_scene.data.synth_mesh import (Mesh, arc, blob, box, concat, cylinder, lathe, rot_x, rot_y,
                                       rot_z, superellipsoid, tube)

Top = Tuple[float, float, float, float, float]   # x0, x1, y0, y1, z (local frame, metres)


@dataclass
class Item:
    kind: str
    mesh: Mesh
    width: float                 # x extent, centred on x = 0
    depth: float                 # y extent, y in [0, depth]
    height: float
    tops: List[Top] = field(default_factory=list)


def _u(rng, lo, hi):
    return float(rng.uniform(lo, hi))


def _make(kind, parts, tops=()) -> Item:
    """An Item of the parts (local frame) and their free surfaces ``tops``, moved into the Item
    frame: x centred, y and z from 0. Its footprint is the parts' bounding box, so no builder can
    claim less floor than its mesh covers."""
    mesh = concat(parts)
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    shift = np.array([-(lo[0] + hi[0]) / 2, -lo[1], -lo[2]])
    mesh = mesh.moved(None, shift)
    size = hi - lo
    tops = [(x0 + shift[0], x1 + shift[0], y0 + shift[1], y1 + shift[1], z + shift[2])
            for x0, x1, y0, y1, z in tops]
    return Item(kind, mesh, float(size[0]), float(size[1]), float(size[2]), tops)


# ---------------------------------------------------------------------------------------------
# Small objects (on tables, shelves, counters)


def cup(rng) -> Item:
    r, h = _u(rng, 0.035, 0.05), _u(rng, 0.07, 0.12)
    wall = 0.004
    rb = r * _u(rng, 0.75, 0.95)
    # Outer wall up, over the rim, inner wall down: a real shell, open at the top.
    m = lathe([(rb, 0), (r, h), (r - wall, h), (rb - wall, 0.01), (0.0, 0.01)], 20, cap_bottom=True,
              cap_top=False)
    parts = [m]
    if rng.random() < 0.7:   # a handle
        pts = arc((r, 0, h * 0.5), h * 0.28, -np.pi / 2, np.pi / 2, 8, "xz")
        parts.append(tube(pts, 0.006, 6))
    return _make("cup", parts)


def bottle(rng) -> Item:
    r, h = _u(rng, 0.03, 0.045), _u(rng, 0.2, 0.33)
    neck = _u(rng, 0.011, 0.016)
    sh = h * _u(rng, 0.55, 0.7)
    prof = [(r * 0.95, 0), (r, 0.01), (r, sh), (r * 0.7, sh + 0.03), (neck, sh + 0.07), (neck, h - 0.02),
            (neck * 1.2, h - 0.02), (neck * 1.2, h)]
    return _make("bottle", [lathe(prof, 16)])


def can(rng) -> Item:
    r, h = _u(rng, 0.03, 0.045), _u(rng, 0.1, 0.2)
    return _make("can", [lathe([(r * 0.9, 0), (r, 0.01), (r, h - 0.01), (r * 0.9, h)], 18)])


def bowl(rng) -> Item:
    r, h = _u(rng, 0.07, 0.14), _u(rng, 0.05, 0.09)
    a = np.linspace(0, np.pi / 2, 6)
    outer = [(r * 0.45 + (r - r * 0.45) * np.sin(t), h * (1 - np.cos(t))) for t in a]
    inner = [(x - 0.005, z + 0.005) for x, z in outer[::-1]]
    return _make("bowl", [lathe(outer + inner + [(0.0, 0.005)], 20, cap_top=False)])


def vase(rng) -> Item:
    r, h = _u(rng, 0.04, 0.09), _u(rng, 0.15, 0.4)
    z = np.linspace(0, h, 8)
    k, ph = _u(rng, 1.0, 2.5), _u(rng, 0, np.pi)
    rr = r * (0.75 + 0.3 * np.sin(np.pi * k * z / h + ph))
    prof = list(zip(rr, z)) + [(rr[-1] - 0.005, h), (rr[-1] - 0.005, h * 0.6)]
    return _make("vase", [lathe(prof, 20, cap_top=False)])


def book_stack(rng) -> Item:
    parts, z = [], 0.0
    w, d = _u(rng, 0.15, 0.3), _u(rng, 0.12, 0.22)
    for _ in range(int(rng.integers(1, 6))):
        t = _u(rng, 0.015, 0.05)
        bw, bd = w * _u(rng, 0.8, 1.0), d * _u(rng, 0.8, 1.0)
        parts.append(box((bw, bd, t), (0, 0, z + t / 2)).moved(rot_z(_u(rng, -0.25, 0.25))))
        z += t
    return _make("books", [p.moved(None, (0, d / 2, 0)) for p in parts])


def small_box(rng) -> Item:
    s = rng.uniform([0.06, 0.06, 0.03], [0.3, 0.25, 0.22])
    parts = [box(s, (0, s[1] / 2, s[2] / 2))]
    if rng.random() < 0.5:   # a lid a little wider than the box
        parts.append(box((s[0] + 0.008, s[1] + 0.008, 0.02), (0, s[1] / 2, s[2] - 0.005)))
    return _make("box", parts)


def laptop(rng) -> Item:
    w, d = _u(rng, 0.3, 0.38), _u(rng, 0.21, 0.26)
    a = _u(rng, 1.7, 2.0)   # screen opening angle from the keyboard
    base = box((w, d, 0.018), (0, d / 2, 0.009))
    screen = box((w, 0.007, d), (0, 0, d / 2)).moved(rot_x(a - np.pi / 2), (0, 0.01, 0.018))
    return _make("laptop", [base, screen])


def keyboard(rng) -> Item:
    w, d = _u(rng, 0.35, 0.45), _u(rng, 0.12, 0.16)
    parts = [box((w, d, 0.015), (0, d / 2, 0.0075))]
    # Key rows stand out a few mm: the fine ridges a 2.5 cm voxel barely resolves.
    for r in range(4):
        parts.append(box((w * 0.9, d * 0.17, 0.008), (0, d * (0.2 + 0.2 * r), 0.019)))
    mouse = superellipsoid((0.03, 0.05, 0.018), 0.8, 0.8, 6, (w / 2 + 0.08, d / 2, 0.018))
    return _make("keyboard", parts + [mouse])


def potted_plant(rng, scale: float = 1.0) -> Item:
    """A pot with leaves on stems, or a pot with a leafy bush; ``scale`` 1 is a table plant."""
    rb, rt = _u(rng, 0.05, 0.08) * scale, _u(rng, 0.07, 0.11) * scale
    hp = _u(rng, 0.08, 0.14) * scale
    pot = lathe([(rb, 0), (rt, hp), (rt + 0.01 * scale, hp), (rt + 0.01 * scale, hp + 0.015 * scale),
                 (rt - 0.005, hp + 0.015 * scale), (rt - 0.005, hp - 0.02 * scale), (0.0, hp - 0.02 * scale)],
                20, cap_top=False)
    parts = [pot]
    top = hp - 0.02 * scale
    if rng.random() < 0.6:
        n = int(rng.integers(8, 22))
        for _ in range(n):
            az, el = _u(rng, 0, 2 * np.pi), _u(rng, 0.35, 1.3)
            length = _u(rng, 0.12, 0.3) * scale
            base = np.array([_u(rng, -0.3, 0.3) * rt, _u(rng, -0.3, 0.3) * rt, top])
            dirn = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
            tip = base + dirn * length
            mid = (base + tip) / 2 + np.array([0, 0, 0.05 * scale])
            parts.append(tube([base, mid, tip], 0.003 * scale, 5, caps=False))
            # The leaf: a flat ellipsoid at the stem's tip, pointing along the stem and drooping.
            lw, ll = _u(rng, 0.03, 0.07) * scale, _u(rng, 0.06, 0.15) * scale
            leaf = superellipsoid((ll / 2, lw / 2, 0.003), 1.0, 1.0, 6)
            leaf = leaf.moved(rot_z(az) @ rot_y(_u(rng, -0.2, 0.6)), tip + ll / 2 * np.array(
                [np.cos(az), np.sin(az), 0]))
            parts.append(leaf)
        h = top + 0.35 * scale
    else:
        h = top
        for _ in range(int(rng.integers(3, 7))):
            b = blob(rng, _u(rng, 0.06, 0.12) * scale, 10, 4, 0.3)
            off = np.array([_u(rng, -0.5, 0.5) * rt, _u(rng, -0.5, 0.5) * rt, top + _u(rng, 0, 0.15) * scale])
            parts.append(b.moved(None, off))
            h = max(h, off[2] + 0.2 * scale)
    ext = 2 * max(rt + 0.01, 0.15 * scale)
    return _make("plant", [p.moved(None, (0, ext / 2, 0)) for p in parts])


def desk_lamp(rng) -> Item:
    rb = _u(rng, 0.06, 0.09)
    base = lathe([(rb, 0), (rb, 0.02), (rb * 0.6, 0.03)], 18)
    a1, a2 = _u(rng, 0.25, 0.4), _u(rng, 0.2, 0.35)
    p0 = np.array([0, 0, 0.03])
    p1 = p0 + a1 * np.array([0, np.sin(0.3), np.cos(0.3)])
    p2 = p1 + a2 * np.array([0, np.cos(0.6), -np.sin(0.6)])
    head = lathe([(0.01, 0), (0.06, -0.08)], 16, cap_bottom=False, cap_top=False).moved(rot_x(-0.5), p2)
    parts = [base, tube([p0, p1], 0.007, 6), tube([p1, p2], 0.007, 6), head]
    return _make("desk_lamp", [p.moved(None, (0, rb, 0)) for p in parts])


def printer(rng) -> Item:
    w, d, h = _u(rng, 0.35, 0.5), _u(rng, 0.3, 0.45), _u(rng, 0.15, 0.3)
    parts = [box((w, d, h), (0, d / 2, h / 2)),
             box((w * 0.7, 0.02, h * 0.5), (0, d * 0.1, h + h * 0.2)).moved(rot_x(-0.4), (0, 0, 0)),
             box((w * 0.6, 0.15, 0.01), (0, d + 0.06, h * 0.3))]
    return _make("printer", parts)


SMALL_KINDS: Dict[str, Tuple[Callable, float]] = {
    "cup": (cup, 0.16), "bottle": (bottle, 0.12), "can": (can, 0.06), "bowl": (bowl, 0.08),
    "vase": (vase, 0.1), "books": (book_stack, 0.14), "box": (small_box, 0.12), "laptop": (laptop, 0.05),
    "plant": (potted_plant, 0.09), "desk_lamp": (desk_lamp, 0.05), "printer": (printer, 0.04),
    "keyboard": (keyboard, 0.03),
}


def small_object(rng, max_w: float, max_d: float, max_h: float = 1.0) -> Optional[Item]:
    """A random small object that fits a max_w x max_d surface under max_h metres, or None."""
    names = list(SMALL_KINDS)
    p = np.array([SMALL_KINDS[n][1] for n in names])
    for _ in range(3):
        it = SMALL_KINDS[names[int(rng.choice(len(names), p=p / p.sum()))]][0](rng)
        if it.width <= max_w and it.depth <= max_d and it.height <= max_h:
            return it
    return None


def dress_top(rng, top: Top, fill: float, max_h: float = 1.0) -> List[Mesh]:
    """Small objects standing on the surface ``top`` (local frame), about ``fill`` of its area."""
    x0, x1, y0, y1, z = top
    out, taken = [], []
    budget = fill * (x1 - x0) * (y1 - y0)
    for _ in range(12):
        if budget <= 0:
            break
        it = small_object(rng, x1 - x0, y1 - y0, max_h)
        if it is None:
            continue
        cx = _u(rng, x0 + it.width / 2, x1 - it.width / 2)
        cy = _u(rng, y0, y1 - it.depth)
        rect = (cx - it.width / 2, cx + it.width / 2, cy, cy + it.depth)
        if any(rect[0] < b[1] and rect[1] > b[0] and rect[2] < b[3] and rect[3] > b[2] for b in taken):
            continue
        taken.append(rect)
        yaw = _u(rng, -0.6, 0.6)
        c = np.array([0.0, it.depth / 2, 0.0])
        out.append(it.mesh.moved(None, -c).moved(rot_z(yaw), c + np.array([cx, cy, z])))
        budget -= it.width * it.depth
    return out


def book_row(rng, x0: float, x1: float, depth: float, z: float, max_h: float) -> List[Mesh]:
    """Books standing on a shelf from x0 to x1 (back at y = 0), some leaning, with gaps."""
    out, x = [], x0
    while x < x1 - 0.02:
        if rng.random() < 0.12:   # a gap, or an object between the books
            x += _u(rng, 0.03, 0.15)
            continue
        t = _u(rng, 0.015, 0.06)
        if x + t > x1:
            break
        bh = min(max_h, _u(rng, 0.15, 0.32))
        bd = min(depth, _u(rng, 0.12, 0.25))
        b = box((t, bd, bh), (0, 0, bh / 2))
        lean = _u(rng, -0.25, 0.25) if rng.random() < 0.15 else 0.0
        out.append(b.moved(rot_y(lean), (x + t / 2, depth - bd / 2 - _u(rng, 0, 0.03), z)))
        x += t + (abs(lean) * bh if lean else 0.002)
    return out


# ---------------------------------------------------------------------------------------------
# Seating


def _legs(rng, w, d, h, inset, style=None) -> List[Mesh]:
    """Four legs under a w x d footprint (y from 0 to d) of height h, ``inset`` from the edges."""
    style = style or rng.choice(["square", "round", "tapered"])
    t = _u(rng, 0.03, 0.05)
    out = []
    for sx in (-1, 1):
        for y in (inset, d - inset):
            c = (sx * (w / 2 - inset), y)
            if style == "square":
                out.append(box((t, t, h), (c[0], c[1], h / 2)))
            elif style == "round":
                out.append(cylinder(t / 2, h, 10).moved(None, (c[0], c[1], 0)))
            else:
                out.append(lathe([(t * 0.3, 0), (t * 0.55, h)], 10).moved(None, (c[0], c[1], 0)))
    return out


def chair(rng) -> Item:
    w, d, sh = _u(rng, 0.4, 0.52), _u(rng, 0.42, 0.52), _u(rng, 0.42, 0.48)
    st = _u(rng, 0.02, 0.05)
    parts = _legs(rng, w, d, sh - st, 0.03)
    if rng.random() < 0.5:
        parts.append(superellipsoid((w / 2, d / 2, st / 2), 0.2, 0.3, 8, (0, d / 2, sh - st / 2)))
    else:
        parts.append(box((w, d, st), (0, d / 2, sh - st / 2)))
    bh = _u(rng, 0.35, 0.5)
    tilt = rot_x(-_u(rng, 0.05, 0.2))
    style = rng.integers(3)
    back = []
    post = 0.03
    for sx in (-1, 1):
        back.append(box((post, post, bh), (sx * (w / 2 - 0.02), 0, bh / 2)))
    if style == 0:       # solid, slightly curved panel
        back.append(superellipsoid((w / 2 - 0.01, 0.012, bh * 0.3), 0.3, 0.5, 8, (0, 0.005, bh * 0.65)))
    elif style == 1:     # horizontal slats
        n = int(rng.integers(2, 5))
        for k in range(n):
            back.append(box((w - 0.04, 0.015, 0.05), (0, 0, bh * (0.35 + 0.6 * k / max(n - 1, 1)) - 0.03)))
    else:                # vertical spindles under a top rail
        back.append(box((w - 0.02, 0.03, 0.05), (0, 0, bh - 0.025)))
        for k in range(int(rng.integers(3, 7))):
            x = -w / 2 + 0.05 + (w - 0.1) * (k + 0.5) / 6
            back.append(cylinder(0.008, bh - 0.05, 8).moved(None, (x, 0, 0)))
    parts += [b.moved(tilt, (0, 0.02, sh)) for b in back]
    if rng.random() < 0.25:  # arm rests
        for sx in (-1, 1):
            x = sx * (w / 2 - 0.02)
            parts.append(tube([(x, 0.03, sh + 0.22), (x, d - 0.05, sh + 0.22), (x, d - 0.05, sh)], 0.012, 8))
    return _make("chair", parts)


def office_chair(rng) -> Item:
    sh = _u(rng, 0.44, 0.52)
    parts = []
    c = np.array([0, 0.3, 0])
    for k in range(5):
        a = 2 * np.pi * k / 5 + _u(rng, 0, 0.2)
        tip = c + 0.28 * np.array([np.cos(a), np.sin(a), 0]) + np.array([0, 0, 0.06])
        parts.append(tube([c + (0, 0, 0.1), tip], 0.015, 6))
        parts.append(superellipsoid((0.025, 0.025, 0.025), 1, 1, 5, tip - (0, 0, 0.035)))
    parts.append(cylinder(0.025, sh - 0.14, 12).moved(None, c + (0, 0, 0.1)))
    parts.append(superellipsoid((0.25, 0.24, 0.04), 0.4, 0.3, 8, c + (0, 0, sh)))
    bh = _u(rng, 0.35, 0.55)
    back = superellipsoid((0.22, 0.03, bh / 2), 0.4, 0.4, 8)
    parts.append(back.moved(rot_x(-0.15), c + (0, -0.23, sh + 0.1 + bh / 2)))
    parts.append(box((0.06, 0.02, 0.2), c + (0, -0.25, sh + 0.05)))
    if rng.random() < 0.7:
        for sx in (-1, 1):
            x = sx * 0.24
            parts.append(tube([c + (x, -0.05, sh), c + (x, -0.05, sh + 0.2), c + (x, 0.15, sh + 0.2)], 0.015, 6))
    return _make("office_chair", parts)


def stool(rng) -> Item:
    r, h = _u(rng, 0.15, 0.2), _u(rng, 0.45, 0.75)
    parts = [lathe([(r, h - 0.03), (r, h), (0.0, h)], 20)]
    n = int(rng.integers(3, 5))
    ring = []
    for k in range(n):
        a = 2 * np.pi * k / n
        top = np.array([0.7 * r * np.cos(a), 0.7 * r * np.sin(a), h - 0.03])
        foot = np.array([1.2 * r * np.cos(a), 1.2 * r * np.sin(a), 0])
        parts.append(tube([foot, top], 0.012, 6))
        ring.append(foot + 0.35 * (top - foot))
    loop = np.array(ring + ring[:1])
    parts.append(tube(loop, 0.008, 5))
    return _make("stool", [p.moved(None, (0, 1.2 * r, 0)) for p in parts])


def sofa(rng, seats: Optional[int] = None) -> Item:
    seats = int(rng.integers(1, 4)) if seats is None else seats
    cw = _u(rng, 0.55, 0.7)
    arm = _u(rng, 0.1, 0.22)
    w, d = seats * cw + 2 * arm, _u(rng, 0.8, 0.95)
    base_h, seat_h = _u(rng, 0.08, 0.15), _u(rng, 0.38, 0.45)
    parts = []
    for sx in (-1, 1):   # feet
        for y in (0.06, d - 0.06):
            parts.append(cylinder(0.02, base_h, 8).moved(None, (sx * (w / 2 - 0.06), y, 0)))
    parts.append(box((w, d, seat_h - base_h - 0.1), (0, d / 2, base_h + (seat_h - base_h - 0.1) / 2)))
    back_d = _u(rng, 0.15, 0.25)
    for k in range(seats):
        x = -w / 2 + arm + cw * (k + 0.5)
        parts.append(superellipsoid((cw / 2 - 0.01, (d - back_d) / 2, 0.06), 0.3, 0.25, 8,
                                    (x, back_d + (d - back_d) / 2, seat_h - 0.05)))
        cush = superellipsoid((cw / 2 - 0.01, 0.09, 0.22), 0.4, 0.35, 8)
        parts.append(cush.moved(rot_x(-0.2), (x, back_d / 2 + 0.02, seat_h + 0.2)))
    parts.append(box((w, back_d, 0.35), (0, back_d / 2, seat_h - 0.1 + 0.175)))
    arm_h = _u(rng, 0.55, 0.7)
    for sx in (-1, 1):
        parts.append(superellipsoid((arm / 2, d / 2, (arm_h - base_h) / 2), 0.3, 0.3, 8,
                                    (sx * (w / 2 - arm / 2), d / 2, base_h + (arm_h - base_h) / 2)))
    for _ in range(int(rng.integers(0, 3))):   # throw pillows
        x = _u(rng, -w / 2 + arm + 0.2, w / 2 - arm - 0.2)
        p = superellipsoid((0.2, 0.07, 0.2), 0.6, 0.6, 8)
        parts.append(p.moved(rot_z(_u(rng, -0.4, 0.4)) @ rot_x(-0.35), (x, back_d + 0.1, seat_h + 0.18)))
    return _make("sofa" if seats > 1 else "armchair", parts)


def bed(rng) -> Item:
    w, length = _u(rng, 0.9, 1.8), _u(rng, 1.95, 2.1)
    fh, mh = _u(rng, 0.2, 0.35), _u(rng, 0.15, 0.25)
    parts = _legs(rng, w, length, 0.06, 0.05, "square")
    parts.append(box((w, length, fh - 0.06), (0, length / 2, 0.06 + (fh - 0.06) / 2)))
    parts.append(superellipsoid((w / 2 - 0.02, length / 2 - 0.03, mh / 2), 0.25, 0.15, 8,
                                (0, length / 2, fh + mh / 2)))
    top = fh + mh
    hb_h = _u(rng, 0.25, 0.45)
    parts.append(superellipsoid((w / 2 + 0.03, 0.04, (top + hb_h) / 2), 0.15, 0.1, 8,
                                (0, 0.04, (top + hb_h) / 2)))
    n_p = 1 if w < 1.3 else 2
    for k in range(n_p):
        x = -w / 2 + w * (k + 0.5) / n_p
        parts.append(superellipsoid((w / n_p / 2 - 0.06, 0.18, 0.07), 0.6, 0.5, 8, (x, 0.3, top + 0.05)))
    # A blanket over the lower part: a rippled slab a little wider than the mattress.
    bl = _u(rng, 0.5, 0.75) * length
    blanket = superellipsoid((w / 2 + 0.03, bl / 2, 0.04), 0.2, 0.1, 10)
    v = blanket.vertices.copy()
    v[:, 2] += 0.02 * np.sin(v[:, 0] * _u(rng, 6, 14)) * np.cos(v[:, 1] * _u(rng, 3, 8))
    parts.append(Mesh(v, blanket.triangles).moved(None, (0, length - bl / 2, top + 0.01)))
    return _make("bed", parts)


# ---------------------------------------------------------------------------------------------
# Tables and desks


def table(rng) -> Item:
    shape = rng.choice(["rect", "round", "oval", "trestle"], p=[0.45, 0.25, 0.15, 0.15])
    h = _u(rng, 0.72, 0.78)
    th = _u(rng, 0.025, 0.05)
    parts = []
    if shape in ("round", "oval"):
        r = _u(rng, 0.4, 0.6)
        sx = 1.0 if shape == "round" else _u(rng, 1.4, 1.9)
        parts.append(lathe([(r, h - th), (r, h), (0.0, h)], 32).scaled((sx, 1, 1)))
        w, d = 2 * r * sx, 2 * r
        if shape == "round" and rng.random() < 0.6:   # a pedestal
            rb = _u(rng, 0.2, 0.3)
            parts.append(lathe([(rb, 0), (rb, 0.03), (0.06, 0.08), (0.04, h - th - 0.05), (0.1, h - th)], 24))
        else:
            for k in range(4):
                a = np.pi / 4 + k * np.pi / 2
                parts.append(cylinder(0.02, h - th, 10).moved(None, (0.6 * r * sx * np.cos(a), 0.6 * r * np.sin(a), 0)))
        parts = [p.moved(None, (0, d / 2, 0)) for p in parts]
        tops = [(-w / 2 * 0.7, w / 2 * 0.7, d * 0.15, d * 0.85, h)]
        return _make("table", parts, tops)
    w, d = _u(rng, 0.8, 1.8), _u(rng, 0.6, 1.0)
    if rng.random() < 0.4:
        parts.append(superellipsoid((w / 2, d / 2, th / 2), 0.2, 0.15, 8, (0, d / 2, h - th / 2)))
    else:
        parts.append(box((w, d, th), (0, d / 2, h - th / 2)))
    if shape == "trestle":
        for sx in (-1, 1):
            x = sx * (w / 2 - 0.15)
            parts.append(box((0.06, d * 0.8, 0.05), (x, d / 2, 0.025)))
            parts.append(box((0.06, 0.06, h - th - 0.05), (x, d / 2, (h - th) / 2 + 0.025)))
            parts.append(box((0.06, d * 0.7, 0.05), (x, d / 2, h - th - 0.025)))
        parts.append(box((w - 0.3, 0.04, 0.06), (0, d / 2, 0.3)))
    else:
        parts += _legs(rng, w, d, h - th, 0.05)
        if rng.random() < 0.6:   # an apron under the top
            parts.append(box((w - 0.1, 0.02, 0.08), (0, 0.05, h - th - 0.04)))
            parts.append(box((w - 0.1, 0.02, 0.08), (0, d - 0.05, h - th - 0.04)))
        if rng.random() < 0.2:   # a lower shelf
            parts.append(box((w - 0.1, d - 0.1, 0.02), (0, d / 2, 0.2)))
    return _make("table", parts, [(-w / 2 + 0.05, w / 2 - 0.05, 0.05, d - 0.05, h)])


def coffee_table(rng) -> Item:
    h = _u(rng, 0.35, 0.48)
    w, d = _u(rng, 0.7, 1.2), _u(rng, 0.45, 0.7)
    parts = []
    if rng.random() < 0.4:
        parts.append(lathe([(0.5, h - 0.03), (0.5, h), (0.0, h)], 32).scaled((w, d, 1)).moved(None, (0, d / 2, 0)))
    else:
        parts.append(box((w, d, 0.03), (0, d / 2, h - 0.015)))
    parts += _legs(rng, w * 0.85, d * 0.85, h - 0.03, 0.03)
    parts[-4:] = [p.moved(None, (0, d * 0.075, 0)) for p in parts[-4:]]
    if rng.random() < 0.5:
        parts.append(box((w * 0.8, d * 0.8, 0.02), (0, d / 2, 0.12)))
    return _make("coffee_table", parts, [(-w * 0.4, w * 0.4, d * 0.15, d * 0.85, h)])


def monitor(rng) -> Item:
    w = _u(rng, 0.45, 0.65)
    h = w * _u(rng, 0.55, 0.65)
    foot = rng.random() < 0.5
    parts = [box((0.22, 0.18, 0.015), (0, 0.1, 0.0075)) if foot else
             lathe([(0.1, 0), (0.1, 0.012), (0.03, 0.02)], 16).moved(None, (0, 0.1, 0))]
    parts.append(box((0.05, 0.025, 0.12), (0, 0.07, 0.08)))
    z0 = _u(rng, 0.08, 0.14)
    parts.append(box((w, 0.02, h), (0, 0.1, z0 + h / 2)))
    parts.append(superellipsoid((w * 0.3, 0.03, h * 0.3), 0.5, 0.5, 6, (0, 0.07, z0 + h / 2)))
    return _make("monitor", parts)


def desk(rng) -> Item:
    w, d, h = _u(rng, 1.0, 1.6), _u(rng, 0.6, 0.8), _u(rng, 0.72, 0.76)
    th = 0.03
    parts = [box((w, d, th), (0, d / 2, h - th / 2))]
    side = rng.choice([-1, 1])
    pw = _u(rng, 0.38, 0.45)
    px = side * (w / 2 - pw / 2 - 0.01)
    parts.append(box((pw, d - 0.05, h - th), (px, d / 2 - 0.025, (h - th) / 2)))
    n = int(rng.integers(2, 5))
    dh = (h - th - 0.06) / n
    for k in range(n):   # drawer fronts with a bar handle each
        zc = 0.04 + dh * (k + 0.5)
        parts.append(box((pw - 0.02, 0.02, dh - 0.008), (px, d - 0.04, zc)))
        parts.append(tube([(px - 0.06, d - 0.02, zc), (px - 0.06, d, zc), (px + 0.06, d, zc),
                           (px + 0.06, d - 0.02, zc)], 0.006, 6))
    parts.append(box((0.03, d - 0.05, h - th), (-side * (w / 2 - 0.03), d / 2 - 0.025, (h - th) / 2)))
    parts.append(box((w - pw - 0.05, 0.02, 0.35), (-side * pw / 2, 0.05, h - th - 0.2)))
    top_rest = [(-w / 2 + 0.05, w / 2 - 0.05, 0.05, d - 0.05, h)]
    if rng.random() < 0.8:
        m = monitor(rng)
        mx = _u(rng, -0.15, 0.15) * w
        parts.append(m.mesh.moved(None, (mx, 0.02, h)))
        k = keyboard(rng)
        parts.append(k.mesh.moved(None, (mx, d - 0.08 - k.depth, h)))
        top_rest = [(-w / 2 + 0.05, mx - m.width / 2 - 0.02, 0.05, d - 0.05, h),
                    (mx + m.width / 2 + 0.02, w / 2 - 0.05, 0.05, d - 0.05, h)]
    if rng.random() < 0.4:   # a computer tower beside the pedestal
        tx = -side * (w / 2 - 0.2)
        parts.append(box((0.2, 0.45, 0.42), (tx, d / 2, 0.21)))
    return _make("desk", parts, [t for t in top_rest if t[1] - t[0] > 0.12])


# ---------------------------------------------------------------------------------------------
# Storage


def bookshelf(rng) -> Item:
    w, d, h = _u(rng, 0.6, 1.2), _u(rng, 0.28, 0.4), _u(rng, 1.0, 2.1)
    t = _u(rng, 0.018, 0.03)
    parts = [box((w, 0.01, h), (0, 0.005, h / 2))]
    for sx in (-1, 1):
        parts.append(box((t, d, h), (sx * (w / 2 - t / 2), d / 2, h / 2)))
    parts.append(box((w, d, t), (0, d / 2, h - t / 2)))
    parts.append(box((w - 2 * t, 0.02, 0.08), (0, d - 0.02, 0.04)))   # plinth
    levels = int(rng.integers(3, 7))
    z = 0.08
    step = (h - 0.08 - t) / levels
    tops = []
    for k in range(levels):
        parts.append(box((w - 2 * t, d - 0.01, t), (0, d / 2, z + t / 2)))
        z0 = z + t
        room = step - t - 0.01
        r = rng.random()
        if r < 0.55:
            end = _u(rng, 0.4, 1.0) * (w - 2 * t)
            parts += book_row(rng, -w / 2 + t, -w / 2 + t + end, d - 0.01, z0, room)
            if end < w - 2 * t - 0.15:
                from_x = -w / 2 + t + end + 0.02
                parts += dress_top(rng, (from_x, w / 2 - t, 0.02, d - 0.01, z0), 0.5, room)
        elif r < 0.85:
            parts += dress_top(rng, (-w / 2 + t, w / 2 - t, 0.02, d - 0.01, z0), 0.5, room)
        z += step
    if h < 1.3:
        tops.append((-w / 2 + 0.02, w / 2 - 0.02, 0.03, d - 0.02, h))
    return _make("bookshelf", parts, tops)


def _handle(rng, x, y, z, vertical: bool) -> Mesh:
    if rng.random() < 0.4:
        return lathe([(0.012, 0), (0.008, 0.015), (0.015, 0.025), (0.0, 0.03)], 10).moved(rot_x(-np.pi / 2), (x, y, z))
    L = _u(rng, 0.08, 0.18)
    if vertical:
        pts = [(x, y, z - L / 2), (x, y + 0.025, z - L / 2), (x, y + 0.025, z + L / 2), (x, y, z + L / 2)]
    else:
        pts = [(x - L / 2, y, z), (x - L / 2, y + 0.025, z), (x + L / 2, y + 0.025, z), (x + L / 2, y, z)]
    return tube(pts, 0.006, 6)


def cabinet(rng, tall: Optional[bool] = None) -> Item:
    """A dresser / sideboard / wardrobe: a body on a recessed plinth with drawers or doors."""
    tall = rng.random() < 0.3 if tall is None else tall
    w = _u(rng, 0.5, 1.6) if not tall else _u(rng, 0.6, 1.2)
    d = _u(rng, 0.4, 0.6)
    h = _u(rng, 0.5, 1.2) if not tall else _u(rng, 1.7, 2.1)
    plinth = _u(rng, 0.05, 0.1)
    parts = [box((w - 0.04, d - 0.04, plinth), (0, (d - 0.04) / 2, plinth / 2)),
             box((w, d - 0.02, h - plinth), (0, (d - 0.02) / 2, plinth + (h - plinth) / 2))]
    gap = 0.004
    if not tall and rng.random() < 0.6:   # drawers
        rows, cols = int(rng.integers(2, 5)), int(rng.integers(1, 3))
    else:                                  # doors
        rows, cols = 1, int(rng.integers(1, 3)) if not tall else 2
    fw, fh = w / cols, (h - plinth) / rows
    for r in range(rows):
        for c in range(cols):
            x = -w / 2 + fw * (c + 0.5)
            zc = plinth + fh * (r + 0.5)
            parts.append(box((fw - gap, 0.018, fh - gap), (x, d - 0.02 + 0.009, zc)))
            if rows == 1:   # doors: handles near the meeting edge
                hx = x + (fw / 2 - 0.05) * (1 if c == 0 and cols == 2 else -1)
                parts.append(_handle(rng, hx, d, zc + (0.1 if tall else 0), True))
            else:
                parts.append(_handle(rng, x, d, zc, False))
    if not tall and rng.random() < 0.5:    # a top that overhangs
        parts.append(box((w + 0.03, d + 0.01, 0.025), (0, d / 2, h + 0.0125)))
        h += 0.025
    tops = [(-w / 2 + 0.02, w / 2 - 0.02, 0.02, d - 0.03, h)] if h < 1.5 else []
    return _make("wardrobe" if tall else "cabinet", parts, tops)


def rack(rng) -> Item:
    """Open metal shelving: four thin posts, wire-thin shelves, and boxes and things on them."""
    w, d, h = _u(rng, 0.6, 1.5), _u(rng, 0.3, 0.6), _u(rng, 1.2, 2.0)
    post = _u(rng, 0.015, 0.03)
    parts = []
    for sx in (-1, 1):
        for y in (post, d - post):
            parts.append(box((post, post, h), (sx * (w / 2 - post / 2), y, h / 2)))
    levels = int(rng.integers(3, 6))
    for k in range(levels):
        z = 0.1 + k * (h - 0.15) / (levels - 1)
        parts.append(box((w, d, 0.015), (0, d / 2, z)))
        for y in (post, d - post):   # a lip along the front and the back
            parts.append(box((w, 0.01, 0.03), (0, y, z + 0.015)))
        if k < levels - 1:
            room = (h - 0.15) / (levels - 1) - 0.03
            x = -w / 2 + 0.03
            while x < w / 2 - 0.1:
                if rng.random() < 0.25:
                    x += _u(rng, 0.05, 0.25)
                    continue
                it = small_box(rng) if rng.random() < 0.6 else small_object(rng, w / 2, d - 0.02, room)
                if it is None or it.height > room or x + it.width > w / 2 - 0.02:
                    break
                parts.append(it.mesh.moved(rot_z(_u(rng, -0.1, 0.1)), (x + it.width / 2, _u(rng, 0.01, 0.05), z + 0.0075)))
                x += it.width + _u(rng, 0.01, 0.08)
    return _make("rack", parts)


def kitchen_counter(rng) -> Item:
    w = _u(rng, 1.2, 2.6)
    d, h = 0.6, _u(rng, 0.86, 0.92)
    parts = [box((w, d - 0.05, 0.1), (0, (d - 0.05) / 2 - 0.03, 0.05)),
             box((w, d - 0.02, h - 0.14), (0, (d - 0.02) / 2, 0.1 + (h - 0.14) / 2))]
    n = max(2, int(round(w / 0.5)))
    fw = w / n
    for k in range(n):
        x = -w / 2 + fw * (k + 0.5)
        parts.append(box((fw - 0.004, 0.018, h - 0.18), (x, d - 0.011, 0.1 + (h - 0.18) / 2)))
        parts.append(_handle(rng, x, d, h - 0.14, False))
    parts.append(box((w, d + 0.03, 0.04), (0, (d + 0.03) / 2, h - 0.02)))
    sink_x = _u(rng, -w / 2 + 0.4, w / 2 - 0.4)
    if rng.random() < 0.6:   # a sink rim and a faucet
        parts.append(box((0.5, 0.42, 0.01), (sink_x, d / 2, h + 0.005)))
        spout = [(sink_x, 0.06, h), (sink_x, 0.06, h + 0.25), (sink_x, 0.15, h + 0.32), (sink_x, 0.24, h + 0.25)]
        parts.append(tube(spout, 0.012, 8))
        parts.append(cylinder(0.025, 0.05, 10).moved(None, (sink_x, 0.06, h)))
    if rng.random() < 0.7:   # wall cabinets above
        z0, uh, ud = h + _u(rng, 0.5, 0.6), _u(rng, 0.55, 0.75), 0.33
        parts.append(box((w, ud, uh), (0, ud / 2, z0 + uh / 2)))
        for k in range(n):
            x = -w / 2 + fw * (k + 0.5)
            parts.append(box((fw - 0.004, 0.018, uh - 0.004), (x, ud + 0.009, z0 + uh / 2)))
            parts.append(_handle(rng, x + fw / 2 - 0.05, ud + 0.018, z0 + 0.1, True))
    tops = [(-w / 2 + 0.03, sink_x - 0.3, 0.03, d - 0.05, h), (sink_x + 0.3, w / 2 - 0.03, 0.03, d - 0.05, h)]
    return _make("counter", parts, [t for t in tops if t[1] - t[0] > 0.15])


def fridge(rng) -> Item:
    w, d, h = _u(rng, 0.55, 0.75), _u(rng, 0.6, 0.7), _u(rng, 1.5, 1.9)
    split = h * _u(rng, 0.55, 0.7)
    parts = [box((w, d - 0.04, h), (0, (d - 0.04) / 2, h / 2)),
             box((w - 0.006, 0.04, split - 0.01), (0, d - 0.02, split / 2)),
             box((w - 0.006, 0.04, h - split - 0.01), (0, d - 0.02, split + (h - split) / 2))]
    for z in (split - 0.25, split + 0.2):
        parts.append(_handle(rng, w / 2 - 0.06, d, z, True))
    return _make("fridge", parts)


def tv_stand(rng) -> Item:
    it = cabinet(rng, tall=False)
    tw = min(it.width * 1.1, _u(rng, 0.8, 1.4))
    th = tw * 0.58
    h = it.height
    foot = box((0.3, 0.2, 0.02), (0, it.depth / 2, h + 0.01))
    neck = box((0.06, 0.04, 0.12), (0, it.depth / 2 - 0.02, h + 0.08))
    panel = box((tw, 0.04, th), (0, it.depth / 2 - 0.05, h + 0.1 + th / 2))
    return _make("tv_stand", [it.mesh, foot, neck, panel])


# ---------------------------------------------------------------------------------------------
# Lamps, plants, boxes, bins


def floor_lamp(rng) -> Item:
    h = _u(rng, 1.4, 1.85)
    rb = _u(rng, 0.12, 0.18)
    parts = [lathe([(rb, 0), (rb, 0.02), (rb * 0.5, 0.04), (0.02, 0.05)], 20)]
    if rng.random() < 0.7:   # straight pole, conical shade
        parts.append(cylinder(0.012, h - 0.05, 8, 0.05))
        r0, r1, sh = _u(rng, 0.17, 0.25), _u(rng, 0.1, 0.15), _u(rng, 0.2, 0.3)
        parts.append(lathe([(r0, h - sh), (r1, h)], 24, cap_bottom=False, cap_top=False))
        return _make("floor_lamp", [p.moved(None, (0, r0, 0)) for p in parts])
    reach = _u(rng, 0.5, 0.9)   # an arc lamp: a pole bending over, a dome at its end
    t = np.linspace(0, np.pi / 2, 10)
    h0 = 0.5 * h
    pts = np.concatenate([[[0, 0, 0.05]], np.stack([np.zeros(10), reach * (1 - np.cos(t)),
                                                    h0 + (h - h0) * np.sin(t)], 1)])
    parts.append(tube(pts, 0.012, 8))
    parts.append(lathe([(0.18, -0.12), (0.12, -0.04), (0.02, 0.0)], 20, cap_bottom=False).moved(None, pts[-1]))
    return _make("floor_lamp", [p.moved(None, (0, rb, 0)) for p in parts])


def big_plant(rng) -> Item:
    if rng.random() < 0.5:
        return potted_plant(rng, _u(rng, 2.0, 3.5))
    # A small tree: trunk, branches, clumps of foliage.
    pot = potted_plant(rng, 2.5)
    top = pot.height * 0.4
    parts = [pot.mesh]
    c = np.array([0, pot.depth / 2, 0])
    h = _u(rng, 1.0, 1.7)
    trunk = [c + (0, 0, top), c + (_u(rng, -0.05, 0.05), _u(rng, -0.05, 0.05), h * 0.5), c + (0, 0, h * 0.8)]
    parts.append(tube(trunk, 0.02, 8))
    for _ in range(int(rng.integers(4, 9))):
        at = c + np.array([_u(rng, -0.25, 0.25), _u(rng, -0.25, 0.25), _u(rng, h * 0.55, h)])
        parts.append(tube([trunk[1], at], 0.008, 6))
        parts.append(blob(rng, _u(rng, 0.1, 0.18), 10, 4, 0.35).moved(None, at - (0, 0, 0.08)))
    w = max(pot.width, 0.8)
    return _make("plant", [p.moved(None, (0, (w - pot.depth) / 2, 0)) for p in parts])


def box_stack(rng) -> Item:
    parts, z = [], 0.0
    w0, d0 = _u(rng, 0.3, 0.7), _u(rng, 0.3, 0.6)
    for _ in range(int(rng.integers(1, 5))):
        s = (w0 * _u(rng, 0.6, 1.0), d0 * _u(rng, 0.6, 1.0), _u(rng, 0.15, 0.45))
        b = [box(s, (0, 0, s[2] / 2))]
        if rng.random() < 0.3:   # open flaps standing up
            for sy in (-1, 1):
                b.append(box((s[0], 0.005, s[1] * 0.4), (0, sy * s[1] / 2, s[2] + s[1] * 0.18)).moved(
                    rot_x(sy * 0.3), (0, 0, 0)))
        yaw = _u(rng, -0.3, 0.3)
        off = (_u(rng, -0.05, 0.05), d0 / 2 + _u(rng, -0.05, 0.05), z)
        parts += [p.moved(rot_z(yaw), off) for p in b]
        z += s[2]
        if rng.random() < 0.3:
            break
    return _make("boxes", parts)


def trash_bin(rng) -> Item:
    r, h = _u(rng, 0.12, 0.2), _u(rng, 0.3, 0.55)
    rb = r * _u(rng, 0.75, 1.0)
    m = lathe([(rb, 0), (r, h), (r - 0.005, h), (rb - 0.005, 0.01), (0.0, 0.01)], 20, cap_top=False)
    return _make("bin", [m.moved(None, (0, r, 0))])


def bag(rng) -> Item:
    m = blob(rng, _u(rng, 0.12, 0.25), 10, 4, 0.25)
    v = m.vertices
    m = m.moved(None, (-(v[:, 0].max() + v[:, 0].min()) / 2, -v[:, 1].min(), 0))
    return _make("bag", [m])


# ---------------------------------------------------------------------------------------------
# Building elements


def radiator(rng, width: Optional[float] = None) -> Item:
    w = _u(rng, 0.6, 1.4) if width is None else width
    h, d = _u(rng, 0.4, 0.7), _u(rng, 0.07, 0.12)
    z0 = _u(rng, 0.08, 0.15)
    pitch = _u(rng, 0.045, 0.08)
    parts = []
    n = max(3, int(w / pitch))
    for k in range(n):   # vertical fins: the comb a radiator shows a scanner
        x = -w / 2 + (k + 0.5) * w / n
        parts.append(box((0.022, d, h), (x, 0.04 + d / 2, z0 + h / 2)))
    for z in (z0 + 0.04, z0 + h - 0.04):
        parts.append(cylinder(0.02, w, 10).moved(rot_y(np.pi / 2), (-w / 2, 0.04 + d / 2, z)))
    for sx in (-1, 1):   # feed pipes down to the floor
        parts.append(cylinder(0.011, z0 + 0.04, 8).moved(None, (sx * (w / 2 + 0.03), 0.04 + d / 2, 0)))
        parts.append(cylinder(0.011, 0.03, 8).moved(rot_y(np.pi / 2), (sx * w / 2 - (0.0 if sx > 0 else 0.03), 0.04 + d / 2, z0 + 0.04)))
    return _make("radiator", parts)


def steps(rng) -> Item:
    n = int(rng.integers(1, 6))
    w = _u(rng, 0.7, 1.3)
    rise, run = _u(rng, 0.14, 0.19), _u(rng, 0.25, 0.32)
    parts = []
    # Steps climb towards the wall (y = 0), each a block with a small nosing.
    for k in range(n):
        depth = run * (n - k)
        parts.append(box((w, depth, rise), (0, depth / 2, rise * (k + 0.5))))
        parts.append(box((w, 0.03, 0.02), (0, depth + 0.01, rise * (k + 1) - 0.01)))
    if n >= 3 and rng.random() < 0.7:   # a hand rail on posts
        xr = w / 2 - 0.04
        pts = []
        for k in range(n):
            y = run * (n - k) - run / 2
            z = rise * (k + 1)
            parts.append(cylinder(0.015, 0.9, 8, z).moved(None, (xr, y, 0)))
            pts.append((xr, y, z + 0.9))
        parts.append(tube(pts, 0.02, 8))
    return _make("steps", parts)


def column(rng, height: float) -> Item:
    if rng.random() < 0.5:
        r = _u(rng, 0.12, 0.3)
        prof = [(r * 1.4, 0), (r * 1.4, 0.08), (r * 1.15, 0.12), (r, 0.16), (r, height - 0.16),
                (r * 1.15, height - 0.12), (r * 1.4, height - 0.08), (r * 1.4, height)]
        m = lathe(prof, 32)
        return _make("column", [m.moved(None, (0, r * 1.4, 0))])
    s = _u(rng, 0.25, 0.6)
    parts = [box((s, s, height), (0, s / 2 + 0.02, height / 2)),
             box((s + 0.04, s + 0.04, 0.1), (0, s / 2 + 0.02, 0.05))]
    return _make("column", parts)


# Weighted catalogue of what stands on the floor: (builder, weight, goes against a wall).
FLOOR_KINDS: Dict[str, Tuple[Callable, float, bool]] = {
    "chair": (chair, 0.12, False), "office_chair": (office_chair, 0.05, False),
    "stool": (stool, 0.03, False), "sofa": (sofa, 0.06, True), "bed": (bed, 0.03, True),
    "table": (table, 0.08, False), "coffee_table": (coffee_table, 0.04, False), "desk": (desk, 0.08, True),
    "bookshelf": (bookshelf, 0.08, True), "cabinet": (cabinet, 0.09, True), "counter": (kitchen_counter, 0.03, True),
    "fridge": (fridge, 0.02, True), "tv_stand": (tv_stand, 0.03, True), "floor_lamp": (floor_lamp, 0.04, False),
    "plant": (big_plant, 0.06, False), "boxes": (box_stack, 0.06, False), "bin": (trash_bin, 0.04, False),
    "bag": (bag, 0.02, False), "steps": (steps, 0.015, True), "radiator": (radiator, 0.03, True),
    "rack": (rack, 0.05, True), "wardrobe": (lambda rng: cabinet(rng, tall=True), 0.03, True),
    "armchair": (lambda rng: sofa(rng, seats=1), 0.03, False),
}

# What a kind of room holds: weights over FLOOR_KINDS for its walls and for its floor, and the
# furniture groups it may have (see synth_room).
ROOM_TYPES: Dict[str, dict] = {
    "kitchen": {"wall": {"counter": 5, "fridge": 1, "cabinet": 2, "rack": 1, "bin": 1, "bookshelf": 0.5,
                         "plant": 0.5},
                "free": {"chair": 2, "stool": 2, "bin": 1, "boxes": 1, "plant": 1, "bag": 0.5},
                "groups": {"table": 1.0}},
    "office": {"wall": {"desk": 4, "bookshelf": 3, "cabinet": 2, "rack": 1.5, "boxes": 1, "plant": 0.5,
                        "bin": 0.5, "wardrobe": 0.5},
               "free": {"office_chair": 2, "boxes": 2, "bin": 1, "plant": 1, "floor_lamp": 0.5, "chair": 1},
               "groups": {"desk": 0.6, "table": 0.4}},
    "living": {"wall": {"sofa": 2, "tv_stand": 2, "bookshelf": 2, "cabinet": 2, "plant": 1, "floor_lamp": 1,
                        "desk": 0.5, "armchair": 1},
               "free": {"armchair": 1, "coffee_table": 1, "plant": 1, "floor_lamp": 1, "bag": 0.5, "boxes": 0.5,
                        "chair": 1},
               "groups": {"lounge": 0.6, "table": 0.4}},
    "bedroom": {"wall": {"cabinet": 2, "wardrobe": 1.5, "desk": 1, "bookshelf": 1, "plant": 0.5, "rack": 0.5},
                "free": {"chair": 1, "bag": 1, "boxes": 1, "bin": 0.5, "floor_lamp": 0.5},
                "groups": {"bed": 0.7, "desk": 0.3}},
    "storage": {"wall": {"rack": 4, "cabinet": 2, "bookshelf": 2, "boxes": 2, "counter": 1, "wardrobe": 1},
                "free": {"boxes": 3, "table": 1, "stool": 1, "bin": 1, "chair": 1},
                "groups": {"table": 1.0}},
}
