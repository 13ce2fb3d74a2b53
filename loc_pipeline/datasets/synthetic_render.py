"""Procedural metric town and a numpy ray caster for the embedded synthetic dataset.

World frame: x east, y north, z up, metres; the ground is the plane z = 0 and the
town occupies [-30, 30] x [-30, 30]. Buildings and street furniture are
axis-aligned boxes standing on the ground. Cameras follow COLMAP: x right,
y down, z forward, x_cam = R x_world + t, pixel (col i, row j) is centred at
image coordinates (i + 0.5, j + 0.5).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

SCENE_VERSION = "synthetic-town-1"

TOWN_HALF = 30.0
GROUND_HALF = 42.0
LOT_EDGES = ((-30.0, -16.0), (-7.0, 7.0), (16.0, 30.0))
FACADE_TEXEL = 0.025
GROUND_TEXEL = 0.035
OBJECT_TEXEL = 0.02
SKY = -1


@dataclass
class Scene:
    """Boxes on a ground plane with mip-mapped RGBA+emission textures packed in one atlas.

    Face ids: 6 * box + 2 * axis + side (side 0 = low plane, 1 = high plane);
    the ground is face ``6 * num_boxes``; sky is -1.
    """

    seed: int
    lo: np.ndarray
    hi: np.ndarray
    kind: list
    face_origin: np.ndarray
    face_u: np.ndarray
    face_v: np.ndarray
    face_normal: np.ndarray
    face_texel: np.ndarray
    level_base: np.ndarray
    level_w: np.ndarray
    level_h: np.ndarray
    atlas: np.ndarray
    lamps: np.ndarray
    sun: np.ndarray

    @property
    def num_boxes(self) -> int:
        return len(self.lo)

    @property
    def ground_face(self) -> int:
        return 6 * len(self.lo)

    def distance_to_surface(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (m) from each point to the nearest scene surface (boxes or ground)."""
        p = np.asarray(points, np.float64).reshape(-1, 3)
        best = np.abs(p[:, 2])
        for lo, hi in zip(self.lo, self.hi):
            q = np.maximum(lo - p, p - hi)
            outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
            inside = np.minimum(q.max(axis=1), 0.0)
            best = np.minimum(best, np.abs(outside + inside))
        return best

    def free_space(self, xy: np.ndarray, margin: float = 1.0) -> np.ndarray:
        """True where a camera at ground position xy is outside every box expanded by margin."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        ok = np.ones(len(xy), bool)
        for lo, hi in zip(self.lo, self.hi):
            inside = np.all((xy > lo[:2] - margin) & (xy < hi[:2] + margin), axis=1)
            ok &= ~inside
        return ok


def _noise(rng, h, w, cell, ch=None):
    """Bicubic value noise in [-0.5, 0.5] with feature size ``cell`` texels."""
    shape = (h, w) if ch is None else (h, w, ch)
    if cell <= 1.5:
        return rng.random(shape, dtype=np.float32) - 0.5
    gh = int(math.ceil(h / cell)) + 3
    gw = int(math.ceil(w / cell)) + 3
    g = rng.random((gh, gw) if ch is None else (gh, gw, ch), dtype=np.float32)
    big = cv2.resize(g, (int(gw * cell), int(gh * cell)), interpolation=cv2.INTER_CUBIC)
    oy = int(rng.integers(0, int(cell) + 1))
    ox = int(rng.integers(0, int(cell) + 1))
    return big[oy:oy + h, ox:ox + w] - 0.5


def _fbm(rng, h, w, texel, cells_m, amps, ch=None):
    out = np.zeros((h, w) if ch is None else (h, w, ch), np.float32)
    for c, a in zip(cells_m, amps):
        out += a * _noise(rng, h, w, c / texel, ch)
    return out


def _rand_color(rng, sat=(0.2, 0.6), val=(0.45, 0.85)):
    hsv = np.uint8([[[rng.integers(0, 180), int(255 * rng.uniform(*sat)), int(255 * rng.uniform(*val))]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32) / 255.0


def _tiles(h, w, texel, tw, th, mortar, rng, jitter, offset_rows=True):
    """Running-bond tile pattern: per-tile brightness jitter and a mortar mask."""
    y = (np.arange(h, dtype=np.float32) + 0.5) * texel
    x = (np.arange(w, dtype=np.float32) + 0.5) * texel
    row = np.floor(y / th).astype(np.int64)
    shift = ((row % 2) * 0.5 * tw) if offset_rows else np.zeros_like(y)
    xs = x[None, :] + shift[:, None]
    col = np.floor(xs / tw).astype(np.int64)
    fx = xs / tw - col
    fy = (y / th - row)[:, None]
    mx = mortar / tw
    my = mortar / th
    mask = (fx < mx) | (fx > 1 - mx) | (fy < my) | (fy > 1 - my)
    table = rng.uniform(-jitter, jitter, 4099).astype(np.float32)
    tone = table[(row[:, None] * 7919 + col * 104729) % 4099]
    return tone, mask


def _shapes(rng, img, emis, n, x_rng, y_rng, size_rng, texel, sat=(0.5, 1.0), lit=0.0):
    """Random posters, discs and ellipses with random colours (make facades distinct)."""
    h, w = img.shape[:2]
    for _ in range(n):
        cx = rng.uniform(*x_rng) / texel
        cy = rng.uniform(*y_rng) / texel
        s = rng.uniform(*size_rng) / texel
        col = tuple(float(c) for c in _rand_color(rng, sat, (0.3, 1.0)))
        kind = rng.integers(0, 4)
        if kind == 0:
            a = s * rng.uniform(0.4, 1.0)
            b = s * rng.uniform(0.4, 1.0)
            p0 = (int(cx - a / 2), int(cy - b / 2))
            p1 = (int(cx + a / 2), int(cy + b / 2))
            cv2.rectangle(img, p0, p1, col, -1)
            for _ in range(int(rng.integers(1, 5))):
                q0 = (int(rng.uniform(p0[0], p1[0])), int(rng.uniform(p0[1], p1[1])))
                q1 = (int(rng.uniform(q0[0], p1[0] + 1)), int(rng.uniform(q0[1], p1[1] + 1)))
                cv2.rectangle(img, q0, q1, tuple(float(c) for c in _rand_color(rng, sat, (0.1, 1.0))), -1)
            if lit > 0 and rng.random() < lit:
                cv2.rectangle(emis, p0, p1, float(rng.uniform(0.3, 0.8)), -1)
        elif kind == 1:
            cv2.circle(img, (int(cx), int(cy)), max(1, int(s / 2)), col, -1, cv2.LINE_AA)
            if rng.random() < 0.6:
                cv2.circle(img, (int(cx), int(cy)), max(1, int(s / 2 * rng.uniform(0.2, 0.7))),
                           tuple(float(c) for c in _rand_color(rng, sat, (0.1, 1.0))), -1, cv2.LINE_AA)
        elif kind == 2:
            cv2.ellipse(img, (int(cx), int(cy)), (max(1, int(s / 2)), max(1, int(s * rng.uniform(0.1, 0.4)))),
                        float(rng.uniform(0, 180)), 0, 360, col, -1, cv2.LINE_AA)
        else:
            pts = np.stack([cx + rng.uniform(-s, s, 3) / 2, cy + rng.uniform(-s, s, 3) / 2], 1)
            cv2.fillPoly(img, [pts.astype(np.int32)], col, cv2.LINE_AA)


def _building_style(rng):
    return dict(
        color=_rand_color(rng, (0.1, 0.55), (0.5, 0.9)),
        material=["plaster", "brick", "stone", "panel"][int(rng.integers(0, 4))],
        brick=(rng.uniform(0.2, 0.3), rng.uniform(0.06, 0.09)),
        block=(rng.uniform(0.5, 1.1), rng.uniform(0.25, 0.5)),
        floor_h=rng.uniform(2.9, 3.6),
        win_w=rng.uniform(0.8, 1.5),
        win_h=rng.uniform(1.2, 1.8),
        spacing=rng.uniform(2.0, 3.4),
        frame=_rand_color(rng, (0.0, 0.5), (0.2, 0.95)),
        glass=_rand_color(rng, (0.1, 0.4), (0.12, 0.35)),
        band=_rand_color(rng, (0.0, 0.3), (0.3, 0.95)),
        shops=rng.random() < 0.7,
    )


def _facade_texture(rng, w_m, h_m, st):
    """RGBA-like texture (RGB albedo + night emission) of one facade, metric texel size."""
    t = FACADE_TEXEL
    w = max(2, int(math.ceil(w_m / t)))
    h = max(2, int(math.ceil(h_m / t)))
    base = st["color"] * (1 + 0.12 * rng.standard_normal(3).astype(np.float32))
    img = np.empty((h, w, 3), np.float32)
    img[:] = np.clip(base, 0.05, 1.0)
    img *= 1 + _fbm(rng, h, w, t, (6.0, 1.5), (0.25, 0.15), 3)
    mat = st["material"]
    if mat == "brick":
        tone, mask = _tiles(h, w, t, st["brick"][0], st["brick"][1], 0.012, rng, 0.22)
        img *= (1 + tone)[..., None]
        img[mask] = img[mask] * 0.35 + 0.55 * st["band"]
    elif mat == "stone":
        tone, mask = _tiles(h, w, t, st["block"][0], st["block"][1], 0.02, rng, 0.15)
        img *= (1 + tone)[..., None]
        img[mask] *= 0.6
    elif mat == "panel":
        tone, mask = _tiles(h, w, t, 1.6, 0.8, 0.03, rng, 0.1, offset_rows=False)
        img *= (1 + tone)[..., None]
        img[mask] *= 0.5
    emis = np.zeros((h, w), np.float32)
    _shapes(rng, img, emis, int(rng.integers(6, 14)), (0, w_m), (0, h_m), (0.5, 3.0), t, (0.05, 0.35))

    fh = st["floor_h"]
    n_floors = max(1, int(h_m // fh))
    band = tuple(float(c) for c in st["band"])
    for k in range(1, n_floors + 1):
        zb = k * fh
        if zb < h_m - 0.3:
            y = int((h_m - zb) / t)
            cv2.rectangle(img, (0, y - int(0.12 / t)), (w, y + int(0.08 / t)), band, -1)
    sp = st["spacing"] * rng.uniform(0.9, 1.1)
    ww, wh = st["win_w"], st["win_h"]
    ncol = max(1, int((w_m - 1.0) // sp))
    x0 = (w_m - ncol * sp) / 2 + sp / 2
    frame = st["frame"]
    for k in range(1, n_floors):
        z0 = k * fh + 0.9
        if z0 + wh > h_m - 0.4:
            break
        for c in range(ncol):
            if rng.random() < 0.1:
                continue
            xc = x0 + c * sp + rng.uniform(-0.03, 0.03)
            px0, px1 = int((xc - ww / 2) / t), int((xc + ww / 2) / t)
            py0, py1 = int((h_m - z0 - wh) / t), int((h_m - z0) / t)
            fr = tuple(float(v) for v in np.clip(frame * rng.uniform(0.85, 1.15), 0, 1))
            cv2.rectangle(img, (px0 - 2, py0 - 2), (px1 + 2, py1 + 3), fr, -1)
            cv2.rectangle(img, (px0 - 4, py1 + 2), (px1 + 4, py1 + 5), band, -1)
            g = np.clip(st["glass"] * rng.uniform(0.5, 1.6), 0, 1)
            gx0, gy0, gx1, gy1 = px0 + 3, py0 + 3, px1 - 3, py1 - 3
            cv2.rectangle(img, (gx0, gy0), (gx1, gy1), tuple(float(v) for v in g), -1)
            ys = int(gy0 + (gy1 - gy0) * rng.uniform(0.2, 0.7))
            cv2.rectangle(img, (gx0, ys), (gx1, gy1), tuple(float(v) for v in np.clip(g * 1.4 + 0.05, 0, 1)), -1)
            r = rng.random()
            if r < 0.45:
                cc = tuple(float(v) for v in _rand_color(rng, (0.2, 0.9), (0.3, 1.0)))
                cw = int((gx1 - gx0) * rng.uniform(0.15, 0.45))
                if rng.random() < 0.5:
                    cv2.rectangle(img, (gx0, gy0), (gx0 + cw, gy1), cc, -1)
                else:
                    cv2.rectangle(img, (gx1 - cw, gy0), (gx1, gy1), cc, -1)
            elif r < 0.7:
                bh = int((gy1 - gy0) * rng.uniform(0.2, 0.8))
                bc = _rand_color(rng, (0.0, 0.3), (0.5, 0.95))
                cv2.rectangle(img, (gx0, gy0), (gx1, gy0 + bh), tuple(float(v) for v in bc), -1)
                for yy in range(gy0 + 2, gy0 + bh, 3):
                    cv2.line(img, (gx0, yy), (gx1, yy), tuple(float(v) for v in bc * 0.7), 1)
            if rng.random() < 0.7:
                mx = (gx0 + gx1) // 2
                cv2.rectangle(img, (mx - 1, gy0), (mx + 1, gy1), fr, -1)
                my = gy0 + (gy1 - gy0) // 3
                cv2.rectangle(img, (gx0, my - 1), (gx1, my + 1), fr, -1)
            if rng.random() < 0.3:
                cv2.rectangle(emis, (gx0, gy0), (gx1, gy1), float(rng.uniform(0.5, 1.0)), -1)
    gy = int((h_m - 0.0) / t)
    if st["shops"] and w_m > 3:
        xs = rng.uniform(0.3, 1.0)
        while xs < w_m - 1.5:
            sw = rng.uniform(1.2, 3.5)
            if xs + sw > w_m - 0.3:
                break
            p0 = (int(xs / t), gy - int(rng.uniform(2.2, 2.7) / t))
            p1 = (int((xs + sw) / t), gy - int(0.3 / t))
            cv2.rectangle(img, (p0[0] - 3, p0[1] - 3), (p1[0] + 3, p1[1] + 3), tuple(float(v) for v in frame), -1)
            cv2.rectangle(img, p0, p1, tuple(float(v) for v in np.clip(st["glass"] * rng.uniform(0.6, 1.4), 0, 1)), -1)
            _shapes(rng, img, emis, int(rng.integers(1, 5)), (xs + 0.3, xs + sw - 0.3), (h_m - 2.3, h_m - 0.7),
                    (0.15, 0.6), t, lit=0.0)
            sign0 = (p0[0], p0[1] - int(0.75 / t))
            cv2.rectangle(img, sign0, (p1[0], p0[1] - int(0.15 / t)),
                          tuple(float(v) for v in _rand_color(rng, (0.5, 1.0), (0.4, 1.0))), -1)
            lc = tuple(float(v) for v in _rand_color(rng, (0.0, 1.0), (0.0, 1.0)))
            lx = sign0[0] + 4
            while lx < p1[0] - 8:
                lw = int(rng.uniform(0.08, 0.25) / t)
                cv2.rectangle(img, (lx, sign0[1] + 4), (lx + lw, p0[1] - int(0.25 / t)), lc, -1)
                lx += lw + int(rng.uniform(0.04, 0.15) / t)
            if rng.random() < 0.6:
                cv2.rectangle(emis, p0, p1, float(rng.uniform(0.4, 0.9)), -1)
            xs += sw + rng.uniform(0.6, 2.5)
            if rng.random() < 0.5 and xs < w_m - 1.3:
                cv2.rectangle(img, (int(xs / t), gy - int(2.1 / t)), (int((xs + 1.0) / t), gy),
                              tuple(float(v) for v in _rand_color(rng, (0.2, 0.8), (0.1, 0.5))), -1)
                xs += 1.0 + rng.uniform(0.5, 1.5)
    else:
        for _ in range(int(rng.integers(1, 3))):
            xd = rng.uniform(0.5, max(0.6, w_m - 1.5))
            cv2.rectangle(img, (int(xd / t), gy - int(2.1 / t)), (int((xd + 1.1) / t), gy),
                          tuple(float(v) for v in _rand_color(rng, (0.2, 0.8), (0.1, 0.5))), -1)
    _shapes(rng, img, emis, int(rng.integers(12, 30)), (0, w_m), (h_m - 3.2, h_m - 0.2), (0.2, 1.2), t, lit=0.15)
    _shapes(rng, img, emis, int(rng.integers(4, 12)), (0, w_m), (0, h_m), (0.3, 1.5), t)
    grime = np.clip((np.arange(h, dtype=np.float32) * t - (h_m - 1.2)) / 1.2, 0, 1)[:, None]
    streak = _noise(rng, 1, w, 0.3 / t)[0][None, :] * np.ones((h, 1), np.float32)
    lum = 1 + _fbm(rng, h, w, t, (0.4, 0.1, 0.04), (0.18, 0.12, 0.1)) + 0.25 * streak - 0.25 * grime
    img *= lum[..., None]
    img += 0.03 * rng.standard_normal((h, w, 1), dtype=np.float32)
    return _pack(img, emis)


def _pack(img, emis):
    out = np.empty(img.shape[:2] + (4,), np.uint8)
    out[..., :3] = np.clip(img * 255 + 0.5, 0, 255)
    out[..., 3] = np.clip(emis * 255 + 0.5, 0, 255)
    return out


def _ground_texture(rng, lots_lo, lots_hi):
    """Asphalt streets, paved plaza and sidewalks, markings and grass outside the town."""
    t = GROUND_TEXEL
    n = int(round(2 * GROUND_HALF / t))
    img = np.empty((n, n, 3), np.float32)
    img[:] = (0.30, 0.30, 0.31)
    img *= 1 + _fbm(rng, n, n, t, (8.0, 2.0), (0.3, 0.2), 3)
    img *= (1 + _fbm(rng, n, n, t, (0.5, 0.12, 0.05), (0.3, 0.2, 0.15)))[..., None]

    def px(x):
        return int(round((x + GROUND_HALF) / t))

    def py(y):
        return int(round((GROUND_HALF - y) / t))

    def region(x0, y0, x1, y1):
        return slice(py(y1), py(y0)), slice(px(x0), px(x1))

    grass = np.ones((n, n), bool)
    grass[region(-TOWN_HALF - 2, -TOWN_HALF - 2, TOWN_HALF + 2, TOWN_HALF + 2)] = False
    gcol = np.array((0.25, 0.42, 0.16), np.float32)
    gtex = gcol * (1 + _fbm(rng, n, n, t, (3.0, 0.7, 0.15, 0.05), (0.4, 0.3, 0.25, 0.2), 3))
    img[grass] = gtex[grass]
    del gtex
    for (x0, y0), (x1, y1) in zip(lots_lo, lots_hi):
        ys, xs = region(x0 - 2.0, y0 - 2.0, x1 + 2.0, y1 + 2.0)
        hh, ww = ys.stop - ys.start, xs.stop - xs.start
        tone, mask = _tiles(hh, ww, t, 0.35, 0.35, 0.02, rng, 0.15, offset_rows=False)
        col = _rand_color(rng, (0.0, 0.25), (0.5, 0.75))
        patch = col * (1 + tone)[..., None] * (1 + _fbm(rng, hh, ww, t, (1.0, 0.1), (0.2, 0.15)))[..., None]
        patch[mask] *= 0.6
        img[ys, xs] = patch
    ys, xs = region(-9.0, -9.0, 9.0, 9.0)
    hh, ww = ys.stop - ys.start, xs.stop - xs.start
    tone, mask = _tiles(hh, ww, t, 0.9, 0.6, 0.025, rng, 0.2)
    col = _rand_color(rng, (0.1, 0.35), (0.55, 0.8))
    patch = col * (1 + tone)[..., None] * (1 + _fbm(rng, hh, ww, t, (2.0, 0.3, 0.07), (0.25, 0.15, 0.1)))[..., None]
    patch[mask] *= 0.55
    img[ys, xs] = patch
    white = (0.85, 0.85, 0.8)
    for c in (-11.5, 11.5):
        for s in np.arange(-TOWN_HALF, TOWN_HALF, 3.0):
            if -9 < s < 9:
                continue
            cv2.rectangle(img, (px(s), py(c + 0.07)), (px(s + 1.5), py(c - 0.07)), white, -1)
            cv2.rectangle(img, (px(c - 0.07), py(s + 1.5)), (px(c + 0.07), py(s)), white, -1)
    for c in (-11.5, 11.5):
        for s in (-9.6, 9.6):
            for k in np.arange(-3.2, 3.2, 0.8):
                cv2.rectangle(img, (px(c + k), py(s + 0.5)), (px(c + k + 0.4), py(s - 0.5)), white, -1)
                cv2.rectangle(img, (px(s - 0.5), py(c + k + 0.4)), (px(s + 0.5), py(c + k)), white, -1)
    emis = np.zeros((n, n), np.float32)
    for _ in range(70):
        x, y = rng.uniform(-TOWN_HALF - 8, TOWN_HALF + 8, 2)
        r = rng.uniform(0.2, 0.5)
        cv2.circle(img, (px(x), py(y)), int(r / t), (0.2, 0.2, 0.22), -1, cv2.LINE_AA)
        cv2.circle(img, (px(x), py(y)), int(r / t * 0.8), (0.35, 0.33, 0.3), 2, cv2.LINE_AA)
    _shapes(rng, img, emis, 500, (0, 2 * GROUND_HALF), (0, 2 * GROUND_HALF), (0.2, 1.5), t, (0.0, 0.5))
    _shapes(rng, img, emis, 160, (GROUND_HALF - 12, GROUND_HALF + 12), (GROUND_HALF - 12, GROUND_HALF + 12),
            (0.2, 1.0), t, (0.6, 1.0))
    for _ in range(150):
        pts = np.cumsum(rng.normal(0, 0.4 / t, (8, 2)), 0) + [px(rng.uniform(-35, 35)), py(rng.uniform(-35, 35))]
        cv2.polylines(img, [pts.astype(np.int32)], False, (0.12, 0.12, 0.12), 2, cv2.LINE_AA)
    img += 0.03 * rng.standard_normal((n, n, 1), dtype=np.float32)
    return _pack(img, emis)


def _object_texture(rng, w_m, h_m):
    t = OBJECT_TEXEL
    w = max(2, int(math.ceil(w_m / t)))
    h = max(2, int(math.ceil(h_m / t)))
    img = np.empty((h, w, 3), np.float32)
    img[:] = _rand_color(rng, (0.2, 0.8), (0.3, 0.8))
    img *= 1 + _fbm(rng, h, w, t, (1.0, 0.2, 0.05), (0.3, 0.2, 0.15), 3)
    emis = np.zeros((h, w), np.float32)
    _shapes(rng, img, emis, int(10 + 12 * w_m * h_m), (0, w_m), (0, h_m), (0.1, 0.8), t, lit=0.2)
    return _pack(img, emis)


def _pyramid(tex):
    levels = [tex]
    while min(levels[-1].shape[:2]) > 4:
        a = levels[-1]
        h, w = a.shape[:2]
        if h % 2 or w % 2:
            a = cv2.copyMakeBorder(a, 0, h % 2, 0, w % 2, cv2.BORDER_REPLICATE)
        levels.append(cv2.resize(a, (a.shape[1] // 2, a.shape[0] // 2), interpolation=cv2.INTER_AREA))
    return levels


def _layout(rng):
    """Building footprints and heights on the 3x3 lot grid (centre lot is the plaza) and plaza furniture."""
    lo, hi, kind = [], [], []
    for i, (x0, x1) in enumerate(LOT_EDGES):
        for j, (y0, y1) in enumerate(LOT_EDGES):
            if i == 1 and j == 1:
                continue
            ins = rng.uniform(0.3, 1.5, 4)
            bx0, bx1, by0, by1 = x0 + ins[0], x1 - ins[1], y0 + ins[2], y1 - ins[3]
            parts = [(bx0, by0, bx1, by1)]
            if rng.random() < 0.4:
                gap = rng.uniform(1.2, 2.5)
                f = rng.uniform(0.35, 0.65)
                if rng.random() < 0.5:
                    xm = bx0 + f * (bx1 - bx0)
                    parts = [(bx0, by0, xm - gap / 2, by1), (xm + gap / 2, by0, bx1, by1)]
                else:
                    ym = by0 + f * (by1 - by0)
                    parts = [(bx0, by0, bx1, ym - gap / 2), (bx0, ym + gap / 2, bx1, by1)]
            for a0, b0, a1, b1 in parts:
                lo.append((a0, b0, 0.0))
                hi.append((a1, b1, float(rng.uniform(6.0, 20.0))))
                kind.append("building")
    spots = [(-4.0, -4.0), (4.0, -4.0), (-4.0, 4.0), (4.0, 4.0)]
    order = rng.permutation(4)
    dims = [(2.4, 2.4, 2.8), (1.0, 1.0, 3.5), (2.2, 0.9, 0.8), (1.2, 1.2, 1.6)]
    for k in range(4):
        cx, cy = spots[order[k]]
        cx += rng.uniform(-1.0, 1.0)
        cy += rng.uniform(-1.0, 1.0)
        dx, dy, dz = dims[k]
        if rng.random() < 0.5:
            dx, dy = dy, dx
        lo.append((cx - dx / 2, cy - dy / 2, 0.0))
        hi.append((cx + dx / 2, cy + dy / 2, dz))
        kind.append("object")
    return np.array(lo), np.array(hi), kind


def _face_frames(lo, hi):
    """Origin, u (texture right) and v (texture down) axes and size of the 6 faces of a box."""
    out = []
    for axis in range(3):
        for side in range(2):
            n = np.zeros(3)
            n[axis] = 1.0 if side else -1.0
            if axis < 2:
                u = np.array([-n[1], n[0], 0.0])
                v = np.array([0.0, 0.0, -1.0])
            elif side:
                u = np.array([1.0, 0.0, 0.0])
                v = np.array([0.0, -1.0, 0.0])
            else:
                u = np.array([1.0, 0.0, 0.0])
                v = np.array([0.0, 1.0, 0.0])
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            corners = corners[np.isclose(corners[:, axis], hi[axis] if side else lo[axis])]
            cu, cv_ = corners @ u, corners @ v
            origin = corners[0] + u * (cu.min() - cu[0]) + v * (cv_.min() - cv_[0])
            out.append((origin, u, v, n, cu.max() - cu.min(), cv_.max() - cv_.min()))
    return out


def make_scene(seed: int = 0) -> Scene:
    """Build the deterministic town of ``seed``: geometry, textures (mip atlas), street lamps and sun."""
    rng = np.random.default_rng([int(seed), 7])
    lo, hi, kind = _layout(rng)
    styles = {}
    origins, us, vs, normals, texels, pyramids = [], [], [], [], [], []
    for b in range(len(lo)):
        st = styles.setdefault(b, _building_style(rng))
        for k, (o, u, v, n, w_m, h_m) in enumerate(_face_frames(lo[b], hi[b])):
            frng = np.random.default_rng([int(seed), 11, b, k])
            if kind[b] == "building":
                if k < 4:
                    tex = _facade_texture(frng, w_m, h_m, st)
                    texel = FACADE_TEXEL
                elif k == 5:
                    tex = _object_texture(frng, min(w_m, 6.0), min(h_m, 6.0))
                    texel = max(w_m, h_m) / max(tex.shape[:2])
                else:
                    tex = np.full((2, 2, 4), 60, np.uint8)
                    texel = max(w_m, h_m)
            else:
                tex = _object_texture(frng, w_m, h_m) if k != 4 else np.full((2, 2, 4), 60, np.uint8)
                texel = OBJECT_TEXEL if k != 4 else max(w_m, h_m)
            origins.append(o)
            us.append(u)
            vs.append(v)
            normals.append(n)
            texels.append(texel)
            pyramids.append(_pyramid(tex))
    lots = [(LOT_EDGES[i][0], LOT_EDGES[j][0]) for i in range(3) for j in range(3) if (i, j) != (1, 1)]
    lots_hi = [(LOT_EDGES[i][1], LOT_EDGES[j][1]) for i in range(3) for j in range(3) if (i, j) != (1, 1)]
    gtex = _ground_texture(np.random.default_rng([int(seed), 13]), lots, lots_hi)
    origins.append(np.array([-GROUND_HALF, GROUND_HALF, 0.0]))
    us.append(np.array([1.0, 0.0, 0.0]))
    vs.append(np.array([0.0, -1.0, 0.0]))
    normals.append(np.array([0.0, 0.0, 1.0]))
    texels.append(GROUND_TEXEL)
    pyramids.append(_pyramid(gtex))

    nlev = max(len(p) for p in pyramids)
    F = len(pyramids)
    base = np.zeros((F, nlev), np.int64)
    lw = np.zeros((F, nlev), np.int64)
    lh = np.zeros((F, nlev), np.int64)
    chunks, off = [], 0
    for f, pyr in enumerate(pyramids):
        for l in range(nlev):
            a = pyr[min(l, len(pyr) - 1)]
            if l < len(pyr):
                chunks.append(a.reshape(-1, 4))
                base[f, l] = off
                off += a.shape[0] * a.shape[1]
            else:
                base[f, l] = base[f, l - 1]
            lh[f, l], lw[f, l] = a.shape[:2]
        if len(pyr) < nlev:
            extra = 2.0 ** (len(pyr) - 1)
            texels[f] = texels[f]
            base[f, len(pyr):] = base[f, len(pyr) - 1]
            del extra
    atlas = np.concatenate(chunks, 0)

    lamps = []
    lrng = np.random.default_rng([int(seed), 17])
    for b in range(len(lo)):
        if kind[b] != "building":
            continue
        c = (lo[b] + hi[b]) / 2
        for axis in range(2):
            side = 1 if c[axis] < 0 else 0
            if abs(c[axis]) < 5:
                continue
            if lrng.random() < 0.75:
                p = np.zeros(3)
                other = 1 - axis
                p[other] = lrng.uniform(lo[b][other] + 1.0, hi[b][other] - 1.0)
                p[axis] = (hi[b][axis] + 0.4) if side else (lo[b][axis] - 0.4)
                p[2] = min(lrng.uniform(3.8, 4.6), hi[b][2] - 0.5)
                lamps.append(p)
    az = rng.uniform(0, 2 * np.pi)
    el = np.deg2rad(rng.uniform(30, 55))
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return Scene(
        seed=int(seed), lo=lo, hi=hi, kind=kind,
        face_origin=np.array(origins, np.float32), face_u=np.array(us, np.float32),
        face_v=np.array(vs, np.float32), face_normal=np.array(normals, np.float32),
        face_texel=np.array(texels, np.float32), level_base=base, level_w=lw, level_h=lh,
        atlas=atlas, lamps=np.array(lamps, np.float64).reshape(-1, 3), sun=sun,
    )


def cast_rays(scene: Scene, origins, dirs, pix=None, rects=None):
    """First hit of each ray: (distance along the unit direction, face id or -1 for sky).

    ``pix``/``rects`` optionally restrict each box to the rays whose pixel lies in its screen rectangle.
    """
    d = np.asarray(dirs, np.float32)
    o = np.asarray(origins, np.float32)
    per_ray = o.ndim == 2
    n = len(d)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
    best = np.full(n, np.inf, np.float32)
    bbox = np.full(n, -1, np.int64)
    for b in range(scene.num_boxes):
        if rects is not None and rects[b] is not None:
            x0, y0, x1, y1 = rects[b]
            idx = np.flatnonzero((pix[:, 0] >= x0) & (pix[:, 0] <= x1) & (pix[:, 1] >= y0) & (pix[:, 1] <= y1))
            if len(idx) == 0:
                continue
            iv = inv[idx]
            oo = o[idx] if per_ray else o
        else:
            idx = None
            iv = inv
            oo = o
        with np.errstate(invalid="ignore"):
            t1 = (scene.lo[b].astype(np.float32) - oo) * iv
            t2 = (scene.hi[b].astype(np.float32) - oo) * iv
            tn = np.minimum(t1, t2).max(axis=1)
            tf = np.maximum(t1, t2).min(axis=1)
        cur = best if idx is None else best[idx]
        hit = (tn <= tf) & (tn > 1e-4) & (tn < cur)
        if idx is None:
            best[hit] = tn[hit]
            bbox[hit] = b
        else:
            hidx = idx[hit]
            best[hidx] = tn[hit]
            bbox[hidx] = b
    oz = o[:, 2] if per_ray else o[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = -oz / d[:, 2]
    g = (d[:, 2] < 0) & (tg > 0) & (tg < best)
    best[g] = tg[g]
    face = np.full(n, SKY, np.int64)
    face[g] = scene.ground_face
    hb = (~g) & (bbox >= 0)
    if hb.any():
        ii = np.flatnonzero(hb)
        p = (o[ii] if per_ray else o) + best[ii, None] * d[ii]
        b = bbox[ii]
        dist = np.empty((len(ii), 6), np.float32)
        dist[:, 0::2] = np.abs(p - scene.lo[b])
        dist[:, 1::2] = np.abs(p - scene.hi[b])
        face[ii] = 6 * b + np.argmin(dist, axis=1)
    best[face == SKY] = np.inf
    return best, face


def _sample_texture(scene, face, p, footprint):
    """Trilinear mip-mapped lookup of RGB albedo + emission at hit points (float32, 0..1)."""
    o = scene.face_origin[face]
    rel = p - o
    texel = scene.face_texel[face]
    uu = np.einsum("ij,ij->i", rel, scene.face_u[face]) / texel
    vv = np.einsum("ij,ij->i", rel, scene.face_v[face]) / texel
    nlev = scene.level_base.shape[1]
    lod = np.clip(np.log2(np.maximum(footprint / texel, 1e-6)), 0, nlev - 1)
    l0 = np.floor(lod).astype(np.int64)
    wl = (lod - l0).astype(np.float32)[:, None]
    l1 = np.minimum(l0 + 1, nlev - 1)
    out = None
    for lev, wgt in ((l0, 1 - wl), (l1, wl)):
        scale = np.exp2(-lev.astype(np.float32))
        x = uu * scale - 0.5
        y = vv * scale - 0.5
        x0 = np.floor(x)
        y0 = np.floor(y)
        fx = (x - x0)[:, None]
        fy = (y - y0)[:, None]
        w = scene.level_w[face, lev]
        h = scene.level_h[face, lev]
        base = scene.level_base[face, lev]
        xi0 = np.clip(x0.astype(np.int64), 0, w - 1)
        xi1 = np.clip(x0.astype(np.int64) + 1, 0, w - 1)
        yi0 = np.clip(y0.astype(np.int64), 0, h - 1) * w + base
        yi1 = np.clip(y0.astype(np.int64) + 1, 0, h - 1) * w + base
        a = scene.atlas
        c = (a[yi0 + xi0] * ((1 - fx) * (1 - fy)) + a[yi0 + xi1] * (fx * (1 - fy))
             + a[yi1 + xi0] * ((1 - fx) * fy) + a[yi1 + xi1] * (fx * fy))
        c *= wgt
        out = c if out is None else out + c
    return out * np.float32(1 / 255)


DAY_HORIZON = np.array([0.80, 0.86, 0.94], np.float32)
DAY_ZENITH = np.array([0.33, 0.52, 0.86], np.float32)
NIGHT_HORIZON = np.array([0.045, 0.05, 0.08], np.float32)
NIGHT_ZENITH = np.array([0.005, 0.008, 0.02], np.float32)
LAMP_COLOR = np.array([1.0, 0.72, 0.42], np.float32)
WINDOW_COLOR = np.array([1.0, 0.82, 0.55], np.float32)


def _shade(scene, origin, d, dist, face, pixel_angle, condition):
    """Linear-ish RGB radiance of each ray (day: sun + sky; night: ambient, lamps, lit windows)."""
    n = len(d)
    col = np.empty((n, 3), np.float32)
    sky = face == SKY
    up = np.clip(d[sky, 2], 0, 1)[:, None]
    if condition == "night":
        col[sky] = NIGHT_HORIZON * (1 - up) + NIGHT_ZENITH * up
    else:
        col[sky] = DAY_HORIZON * (1 - np.sqrt(up)) + DAY_ZENITH * np.sqrt(up)
    ii = np.flatnonzero(~sky)
    if len(ii) == 0:
        return col
    f = face[ii]
    dd = d[ii]
    r = dist[ii]
    p = origin + r[:, None] * dd
    nrm = scene.face_normal[f]
    cos = np.abs(np.einsum("ij,ij->i", nrm, dd))
    footprint = r * pixel_angle / np.maximum(cos, 0.02) ** 0.7
    tex = _sample_texture(scene, f, p, footprint)
    alb = tex[:, :3]
    if condition == "night":
        alb = alb * alb
        light = np.empty((len(ii), 3), np.float32)
        light[:] = np.array([0.035, 0.045, 0.075], np.float32)
        for lp in scene.lamps.astype(np.float32):
            v = lp - p
            d2 = np.einsum("ij,ij->i", v, v)
            ndl = np.maximum(np.einsum("ij,ij->i", nrm, v), 0) / np.sqrt(d2)
            light += (LAMP_COLOR * 9.0) * (ndl / (d2 + 1.0))[:, None]
        c = alb * light + (tex[:, 3:4] ** 1.5) * WINDOW_COLOR * (0.35 + 0.65 * tex[:, :3])
        fog = np.exp(-r / 180.0)[:, None]
        col[ii] = c * fog + NIGHT_HORIZON * (1 - fog)
    else:
        sun = scene.sun.astype(np.float32)
        s = 0.55 + 0.5 * np.maximum(nrm @ sun, 0)
        c = alb * s[:, None]
        fog = np.exp(-r / 400.0)[:, None]
        col[ii] = c * fog + DAY_HORIZON * (1 - fog)
    return col


def _box_rects(scene, R, t, K, width, height):
    rects = []
    for lo, hi in zip(scene.lo, scene.hi):
        c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        pc = c @ R.T + t
        if np.any(pc[:, 2] < 0.05):
            rects.append(None)
            continue
        uv = pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        x0, y0 = uv.min(0) - 1
        x1, y1 = uv.max(0) + 1
        if x1 < 0 or y1 < 0 or x0 > width or y0 > height:
            rects.append((1, 1, 0, 0))
        else:
            rects.append((x0, y0, x1, y1))
    return rects


def render_view(scene: Scene, R, t, K, width: int, height: int, condition: str = "day", rng=None,
                return_depth: bool = False, return_ids: bool = False):
    """Render the scene from world-to-camera pose (R, t) with pinhole K as an (H, W, 3) uint8 RGB image.

    Geometry edges are 2x2 supersampled and textures trilinearly mip-mapped. ``condition`` is "day" or
    "night" (dark, colour cast, lamps, noise). With ``return_depth``/``return_ids`` also returns the
    camera-frame z depth of each pixel centre (inf for sky) and the face id map.
    """
    if condition not in ("day", "night"):
        raise ValueError(f"unknown condition {condition!r}")
    rng = np.random.default_rng(0) if rng is None else rng
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).reshape(3)
    K = np.asarray(K, np.float64)
    C = (-R.T @ t).astype(np.float32)
    Rt = R.T.astype(np.float32)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    pixel_angle = np.float32(1.0 / np.sqrt(fx * fy))
    rects = _box_rects(scene, R, t, K, width, height)

    def trace(u, v):
        dc = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], 1).astype(np.float32)
        norm = np.linalg.norm(dc, axis=1)
        dw = (dc @ Rt.T) / norm[:, None]
        dist, face = cast_rays(scene, C, dw, np.stack([u, v], 1), rects)
        return dc, norm, dw, dist, face

    jj, ii = np.mgrid[0:height, 0:width]
    u = (ii.ravel() + 0.5).astype(np.float32)
    v = (jj.ravel() + 0.5).astype(np.float32)
    dc, norm, dw, dist, face = trace(u, v)
    col = _shade(scene, C, dw, dist, face, pixel_angle, condition)
    ids = face.reshape(height, width)
    edge = np.zeros((height, width), bool)
    dh = ids[:, 1:] != ids[:, :-1]
    dv = ids[1:, :] != ids[:-1, :]
    edge[:, 1:] |= dh
    edge[:, :-1] |= dh
    edge[1:, :] |= dv
    edge[:-1, :] |= dv
    e = np.flatnonzero(edge.ravel())
    if len(e):
        acc = np.zeros((len(e), 3), np.float32)
        for du, dv_ in ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)):
            _, _, dws, ds, fs = trace(u[e] + du, v[e] + dv_)
            acc += _shade(scene, C, dws, ds, fs, pixel_angle * 0.5, condition)
        col[e] = acc * 0.25
    img = col.reshape(height, width, 3)
    depth = (dist / norm).reshape(height, width)
    if condition == "night":
        img = _night_post(scene, img, depth, R, t, K, rng)
    else:
        img = img * np.float32(rng.uniform(0.92, 1.08)) * rng.uniform(0.97, 1.03, 3).astype(np.float32)
        img = img + rng.normal(0, 1.0 / 255, img.shape).astype(np.float32)
    out = np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)
    extra = []
    if return_depth:
        extra.append(depth)
    if return_ids:
        extra.append(ids)
    return (out, *extra) if extra else out


def _night_post(scene, img, depth, R, t, K, rng):
    """Lamp glows, exposure, gamma, colour cast, blur and shot + read noise."""
    h, w = img.shape[:2]
    f = np.sqrt(K[0, 0] * K[1, 1])
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    for lp in scene.lamps:
        pc = R @ lp + t
        if pc[2] < 0.3:
            continue
        u = K[0, 0] * pc[0] / pc[2] + K[0, 2]
        v = K[1, 1] * pc[1] / pc[2] + K[1, 2]
        sig = max(1.0, f * 0.12 / pc[2])
        rad = 6 * sig
        if u < -rad or v < -rad or u > w + rad or v > h + rad:
            continue
        C = -R.T @ t
        dvec = lp - C
        dn = np.linalg.norm(dvec)
        dist, _ = cast_rays(scene, C, (dvec / dn)[None])
        if dist[0] < dn - 0.3:
            continue
        x0, x1 = int(max(0, u - rad)), int(min(w, u + rad + 1))
        y0, y1 = int(max(0, v - rad)), int(min(h, v + rad + 1))
        if x0 >= x1 or y0 >= y1:
            continue
        r2 = ((xx[y0:y1, x0:x1] + 0.5 - u) ** 2 + (yy[y0:y1, x0:x1] + 0.5 - v) ** 2) / (sig * sig)
        glow = 4.0 * np.exp(-0.5 * r2 * 4) + 0.25 * np.exp(-0.5 * r2 / 4)
        img[y0:y1, x0:x1] += glow[..., None] * LAMP_COLOR
    exposure = rng.uniform(0.7, 1.1)
    cast = np.array([[1.08, 0.97, 0.82], [0.86, 0.96, 1.18]][int(rng.integers(0, 2))], np.float32)
    cast = cast * rng.uniform(0.95, 1.05, 3).astype(np.float32)
    lin = np.clip(img * np.float32(exposure) * cast, 0, 4)
    lin = lin / (1 + lin * 0.35)
    disp = np.power(lin, 1 / 2.2, dtype=np.float32)
    disp = cv2.GaussianBlur(disp, (0, 0), 0.7)
    sd = np.sqrt(0.0025 * np.clip(disp, 0, 1) + (3.5 / 255) ** 2)
    return disp + sd * rng.standard_normal(disp.shape, dtype=np.float32)
