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

SCENE_VERSION = "synthetic-town-5"

TOWN_HALF = 30.0
INNER_HALF = 33.0
OUTER_HALF = 100.0
LOT_EDGES = ((-30.0, -16.0), (-7.0, 7.0), (16.0, 30.0))
FACADE_TEXEL = 0.025
GROUND_TEXEL = 0.025
OUTER_TEXEL = 0.15
OBJECT_TEXEL = 0.02
ROOF_TEXEL = 0.1
LIGHTMAP_TEXEL = 0.25
LAMP_POWER = 8.0
SKY = -1

DAY_HORIZON = np.array([0.80, 0.86, 0.94], np.float32)
DAY_ZENITH = np.array([0.33, 0.52, 0.86], np.float32)
NIGHT_HORIZON = np.array([0.045, 0.05, 0.08], np.float32)
NIGHT_ZENITH = np.array([0.005, 0.008, 0.02], np.float32)
NIGHT_AMBIENT = np.array([0.012, 0.016, 0.026], np.float32)
LAMP_COLOR = np.array([1.0, 0.72, 0.42], np.float32)
WINDOW_COLOR = np.array([1.0, 0.82, 0.55], np.float32)
NIGHT_SHOT = 0.006
NIGHT_READ = 10.0 / 255
NIGHT_BLUR = 1.1


@dataclass
class Scene:
    """Boxes on a ground plane, with mip-mapped textures and baked light maps packed in flat atlases.

    Face ids: ``6 * box + 2 * axis + side`` (side 0: the box's low plane along that axis, 1: high
    plane); ``6 * num_boxes`` is the ground inside the town (fine texture), ``6 * num_boxes + 1`` the
    ground outside it; sky is -1. Texture coordinates of a point p on face f, in metres, are
    ``u = ua[f, :3] @ p + ua[f, 3]`` (right) and ``v = va[f, :3] @ p + va[f, 3]`` (down).
    """

    seed: int
    lo: np.ndarray
    hi: np.ndarray
    kind: list
    face_normal: np.ndarray
    face_ua: np.ndarray
    face_va: np.ndarray
    face_size: np.ndarray
    face_texel: np.ndarray
    level_base: np.ndarray
    level_w: np.ndarray
    level_h: np.ndarray
    atlas: np.ndarray
    lm_base: np.ndarray
    lm_w: np.ndarray
    lm_h: np.ndarray
    lm_day: np.ndarray
    lm_night: np.ndarray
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
        """True where a ground position xy is outside every box expanded by ``margin``."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        ok = np.ones(len(xy), bool)
        for lo, hi in zip(self.lo, self.hi):
            ok &= ~np.all((xy > lo[:2] - margin) & (xy < hi[:2] + margin), axis=1)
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
    big -= 0.5
    return big[oy:oy + h, ox:ox + w]


def _fbm(rng, h, w, texel, cells_m, amps, ch=None):
    out = np.zeros((h, w) if ch is None else (h, w, ch), np.float32)
    for c, a in zip(cells_m, amps):
        nz = _noise(rng, h, w, c / texel, ch)
        nz *= a
        out += nz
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


def _spots(rng, img, texel, specs):
    """Irregular light and dark blotches from thresholded value noise (blob features at several scales)."""
    h, w = img.shape[:2]
    fac = np.ones((h, w), np.float32)
    for cell, thr, amp in specs:
        nz = _noise(rng, h, w, cell / texel)
        fac += amp * ((nz < -thr).astype(np.float32) - (nz > thr))
    img *= fac[..., None]


def _building_style(rng):
    return dict(
        color=_rand_color(rng, (0.1, 0.55), (0.5, 0.9)),
        material=["plaster", "brick", "stone", "panel"][int(rng.integers(0, 4))],
        brick=(rng.uniform(0.2, 0.3), rng.uniform(0.06, 0.09)),
        block=(rng.uniform(0.5, 1.1), rng.uniform(0.25, 0.5)),
        floor_h=rng.uniform(2.9, 3.6),
        win_w=rng.uniform(0.8, 1.5),
        win_h=rng.uniform(1.2, 1.8),
        spacing=rng.uniform(1.8, 3.0),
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
    gy = int(h_m / t)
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
    _shapes(rng, img, emis, int(0.4 * w_m * h_m), (0, w_m), (0, h_m), (0.05, 0.35), t, (0.0, 0.8))
    _spots(rng, img, t, ((0.07, 0.3, 0.3), (0.2, 0.32, 0.25)))
    img += 0.03 * rng.standard_normal((h, w, 1), dtype=np.float32)
    return _pack(img, emis)


def _pack(img, emis):
    out = np.empty(img.shape[:2] + (4,), np.uint8)
    img *= 255
    img += 0.5
    out[..., :3] = np.clip(img, 0, 255)
    out[..., 3] = np.clip(emis * 255 + 0.5, 0, 255)
    return out


def _ground_texture(rng, lots_lo, lots_hi):
    """Asphalt streets, paved plaza and sidewalks, markings and grass outside the town."""
    t = GROUND_TEXEL
    n = int(round(2 * INNER_HALF / t))
    img = np.empty((n, n, 3), np.float32)
    img[:] = (0.30, 0.30, 0.31)
    ring = int(round((INNER_HALF - TOWN_HALF - 2) / t))
    for sl in ((slice(0, ring), slice(None)), (slice(n - ring, n), slice(None)),
               (slice(None), slice(0, ring)), (slice(None), slice(n - ring, n))):
        img[sl] = (0.25, 0.42, 0.16)
    m = n // 8 + 1
    fac = cv2.resize(_fbm(rng, m, m, 8 * t, (8.0, 2.0), (0.12, 0.08), 3), (n, n), interpolation=cv2.INTER_LINEAR)
    fac += 1
    img *= fac
    del fac
    fac = _fbm(rng, n, n, t, (3.0, 0.5, 0.12, 0.05), (0.3, 0.3, 0.2, 0.15))
    fac += 1
    img *= fac[..., None]
    del fac

    def px(x):
        return int(round((x + INNER_HALF) / t))

    def py(y):
        return int(round((INNER_HALF - y) / t))

    def region(x0, y0, x1, y1):
        return slice(py(y1), py(y0)), slice(px(x0), px(x1))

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
    _shapes(rng, img, emis, 500, (0, 2 * INNER_HALF), (0, 2 * INNER_HALF), (0.2, 1.5), t, (0.0, 0.5))
    _shapes(rng, img, emis, 160, (INNER_HALF - 12, INNER_HALF + 12), (INNER_HALF - 12, INNER_HALF + 12),
            (0.2, 1.0), t, (0.6, 1.0))
    for _ in range(150):
        pts = np.cumsum(rng.normal(0, 0.4 / t, (8, 2)), 0) + [px(rng.uniform(-35, 35)), py(rng.uniform(-35, 35))]
        cv2.polylines(img, [pts.astype(np.int32)], False, (0.12, 0.12, 0.12), 2, cv2.LINE_AA)
    _shapes(rng, img, emis, 1500, (0, 2 * INNER_HALF), (0, 2 * INNER_HALF), (0.05, 0.3), t, (0.0, 0.9))
    _spots(rng, img, t, ((0.06, 0.3, 0.3), (0.15, 0.32, 0.25)))
    img += 0.03 * rng.standard_normal((n, n, 1), dtype=np.float32)
    return _pack(img, emis)


def _object_texture(rng, w_m, h_m, t):
    w = max(2, int(math.ceil(w_m / t)))
    h = max(2, int(math.ceil(h_m / t)))
    img = np.empty((h, w, 3), np.float32)
    img[:] = _rand_color(rng, (0.2, 0.8), (0.3, 0.8))
    img *= 1 + _fbm(rng, h, w, t, (1.0, 0.2, 0.05), (0.3, 0.2, 0.15), 3)
    emis = np.zeros((h, w), np.float32)
    _shapes(rng, img, emis, int(10 + 12 * w_m * h_m), (0, w_m), (0, h_m), (0.1, 0.8), t, lit=0.2)
    return _pack(img, emis)


def _roof_texture(rng, w_m, h_m):
    """Plain gravel roof (only seen from afar or above)."""
    w = max(2, int(math.ceil(w_m / ROOF_TEXEL)))
    h = max(2, int(math.ceil(h_m / ROOF_TEXEL)))
    img = np.empty((h, w, 3), np.float32)
    img[:] = _rand_color(rng, (0.0, 0.2), (0.3, 0.6))
    img *= 1 + _fbm(rng, h, w, ROOF_TEXEL, (2.0, 0.4), (0.3, 0.2), 3)
    return _pack(img, np.zeros((h, w), np.float32))


def _outer_texture(rng):
    """Coarse meadow with paths and bushes around the town."""
    t = OUTER_TEXEL
    n = int(round(2 * OUTER_HALF / t))
    img = np.empty((n, n, 3), np.float32)
    img[:] = (0.25, 0.42, 0.16)
    img *= 1 + _fbm(rng, n, n, t, (12.0, 3.0, 0.7), (0.4, 0.3, 0.25), 3)
    emis = np.zeros((n, n), np.float32)
    _shapes(rng, img, emis, 900, (0, 2 * OUTER_HALF), (0, 2 * OUTER_HALF), (0.5, 4.0), t, (0.2, 0.7))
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
    splits = 4
    for i, (x0, x1) in enumerate(LOT_EDGES):
        for j, (y0, y1) in enumerate(LOT_EDGES):
            if i == 1 and j == 1:
                continue
            ins = rng.uniform(0.3, 1.5, 4)
            bx0, bx1, by0, by1 = x0 + ins[0], x1 - ins[1], y0 + ins[2], y1 - ins[3]
            parts = [(bx0, by0, bx1, by1)]
            if rng.random() < 0.4 and splits > 0:
                splits -= 1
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
    """(normal, u axis, v axis, origin, width, height) of the 6 faces of a box, in face-id order."""
    out = []
    for axis in range(3):
        for side in range(2):
            n = np.zeros(3)
            n[axis] = 1.0 if side else -1.0
            if axis < 2:
                u = np.array([-n[1], n[0], 0.0])
                v = np.array([0.0, 0.0, -1.0])
            else:
                u = np.array([1.0, 0.0, 0.0])
                v = np.array([0.0, -1.0 if side else 1.0, 0.0])
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            corners = corners[corners[:, axis] == (hi[axis] if side else lo[axis])]
            cu, cv_ = corners @ u, corners @ v
            origin = corners[0] + u * (cu.min() - cu[0]) + v * (cv_.min() - cv_[0])
            out.append((n, u, v, origin, cu.max() - cu.min(), cv_.max() - cv_.min()))
    return out


def _pack_levels(pyramids):
    nlev = max(len(p) for p in pyramids)
    F = len(pyramids)
    base = np.zeros((F, nlev), np.int64)
    lw = np.zeros((F, nlev), np.int64)
    lh = np.zeros((F, nlev), np.int64)
    chunks, off = [], 0
    for f, pyr in enumerate(pyramids):
        for lev in range(nlev):
            if lev < len(pyr):
                a = pyr[lev]
                chunks.append(np.ascontiguousarray(a).view(np.uint32).reshape(-1))
                base[f, lev] = off
                off += a.shape[0] * a.shape[1]
                lh[f, lev], lw[f, lev] = a.shape[:2]
            else:
                base[f, lev], lw[f, lev], lh[f, lev] = base[f, lev - 1], lw[f, lev - 1], lh[f, lev - 1]
    return base, lw, lh, np.concatenate(chunks)


def _place_lamps(rng, lo, hi, kind):
    lamps = []
    for b in range(len(lo)):
        if kind[b] != "building":
            continue
        c = (lo[b] + hi[b]) / 2
        for axis in range(2):
            if abs(c[axis]) < 5 or rng.random() >= 0.75:
                continue
            other = 1 - axis
            p = np.zeros(3)
            p[other] = rng.uniform(lo[b][other] + 1.0, hi[b][other] - 1.0)
            p[axis] = hi[b][axis] + 0.4 if c[axis] < 0 else lo[b][axis] - 0.4
            p[2] = min(rng.uniform(3.8, 4.6), hi[b][2] - 0.5)
            lamps.append(p)
    return np.array(lamps, np.float64).reshape(-1, 3)


def make_scene(seed: int = 0) -> Scene:
    """Build the deterministic town of ``seed``: boxes, textures, lamps, sun and baked light maps."""
    rng = np.random.default_rng([int(seed), 7])
    lo, hi, kind = _layout(rng)
    normals, uas, vas, sizes, texels, pyramids = [], [], [], [], [], []
    flat = np.full((2, 2, 4), 60, np.uint8)
    for b in range(len(lo)):
        st = _building_style(rng)
        for k, (n, u, v, o, w_m, h_m) in enumerate(_face_frames(lo[b], hi[b])):
            frng = np.random.default_rng([int(seed), 11, b, k])
            if k == 4:
                tex, texel = flat, max(w_m, h_m)
            elif kind[b] == "building" and k < 4:
                tex, texel = _facade_texture(frng, w_m, h_m, st), FACADE_TEXEL
            elif kind[b] == "building":
                tex, texel = _roof_texture(frng, w_m, h_m), ROOF_TEXEL
            else:
                tex, texel = _object_texture(frng, w_m, h_m, OBJECT_TEXEL), OBJECT_TEXEL
            normals.append(n)
            uas.append(np.append(u, -u @ o))
            vas.append(np.append(v, -v @ o))
            sizes.append((w_m, h_m))
            texels.append(texel)
            pyramids.append(_pyramid(tex))
    lots = [(LOT_EDGES[i][0], LOT_EDGES[j][0]) for i in range(3) for j in range(3) if (i, j) != (1, 1)]
    lots_hi = [(LOT_EDGES[i][1], LOT_EDGES[j][1]) for i in range(3) for j in range(3) if (i, j) != (1, 1)]
    for half, texel, tex in (
            (INNER_HALF, GROUND_TEXEL, _ground_texture(np.random.default_rng([int(seed), 13]), lots, lots_hi)),
            (OUTER_HALF, OUTER_TEXEL, _outer_texture(np.random.default_rng([int(seed), 14])))):
        normals.append(np.array([0.0, 0.0, 1.0]))
        uas.append(np.array([1.0, 0.0, 0.0, half]))
        vas.append(np.array([0.0, -1.0, 0.0, half]))
        sizes.append((2 * half, 2 * half))
        texels.append(texel)
        pyramids.append(_pyramid(tex))
    base, lw, lh, atlas = _pack_levels(pyramids)
    lamps = _place_lamps(np.random.default_rng([int(seed), 17]), lo, hi, kind)
    az = rng.uniform(0, 2 * np.pi)
    el = np.deg2rad(rng.uniform(35, 60))
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    scene = Scene(
        seed=int(seed), lo=lo, hi=hi, kind=kind, face_normal=np.array(normals, np.float32),
        face_ua=np.array(uas, np.float32), face_va=np.array(vas, np.float32),
        face_size=np.array(sizes, np.float32), face_texel=np.array(texels, np.float32),
        level_base=base, level_w=lw, level_h=lh, atlas=atlas,
        lm_base=None, lm_w=None, lm_h=None, lm_day=None, lm_night=None, lamps=lamps, sun=sun)
    _bake_light_maps(scene)
    return scene


def _bake_light_maps(scene: Scene):
    """Sun visibility (day) and lamp irradiance with shadows (night) on a coarse grid of every face."""
    F = len(scene.face_size)
    bases, ws, hs, pts, nrm = [], [], [], [], []
    off = 0
    for f in range(F):
        w_m, h_m = scene.face_size[f]
        sp = LIGHTMAP_TEXEL if f < scene.ground_face + 1 else 4 * LIGHTMAP_TEXEL
        if f % 6 == 4 and f < scene.ground_face:
            sp = max(w_m, h_m)
        nw = int(math.ceil(w_m / sp)) + 1
        nh = int(math.ceil(h_m / sp)) + 1
        us = np.minimum(np.arange(nw) * sp, w_m)
        vs = np.minimum(np.arange(nh) * sp, h_m)
        uu, vv = np.meshgrid(us, vs)
        ua, va = scene.face_ua[f].astype(np.float64), scene.face_va[f].astype(np.float64)
        n = scene.face_normal[f].astype(np.float64)
        o = -ua[3] * ua[:3] - va[3] * va[:3] + n * (n @ _face_point(scene, f))
        p = o + uu.reshape(-1, 1) * ua[:3] + vv.reshape(-1, 1) * va[:3]
        pts.append(p + 0.02 * n)
        nrm.append(np.repeat(n[None], len(p), 0))
        bases.append(off)
        ws.append(nw)
        hs.append(nh)
        off += nw * nh
    P = np.concatenate(pts)
    N = np.concatenate(nrm)
    sun = scene.sun
    day = np.maximum(N @ sun, 0.0)
    lit = day > 0
    day[lit] *= ~_occluded(scene, P[lit], np.broadcast_to(sun, (lit.sum(), 3)), np.full(lit.sum(), 1e4))
    night = np.zeros((len(P), 3))
    for lp in scene.lamps:
        v = lp - P
        d = np.linalg.norm(v, axis=1)
        ndl = np.einsum("ij,ij->i", N, v) / d
        act = (ndl > 0) & (d < 40)
        vis = ~_occluded(scene, P[act], v[act] / d[act, None], d[act] - 0.05)
        e = np.zeros(len(P))
        e[np.flatnonzero(act)[vis]] = (ndl[act] / (d[act] ** 2 + 1.0))[vis]
        night += e[:, None] * (LAMP_POWER * LAMP_COLOR)
    scene.lm_base = np.array(bases, np.int64)
    scene.lm_w = np.array(ws, np.int64)
    scene.lm_h = np.array(hs, np.int64)
    scene.lm_day = day.astype(np.float32)
    scene.lm_night = night.astype(np.float32)


def _face_point(scene, f):
    if f >= scene.ground_face:
        return np.zeros(3)
    b, k = divmod(f, 6)
    axis, side = divmod(k, 2)
    p = np.zeros(3)
    p[axis] = scene.hi[b][axis] if side else scene.lo[b][axis]
    return p


def _prep_dirs(d):
    d = np.where(d == 0, np.float32(1e-12), d)
    with np.errstate(divide="ignore"):
        inv = np.float32(1.0) / d
    return inv, np.abs(inv)


def _slabs(scene, b, ox, oy, oz, inv, ainv, sl):
    """Entry and exit distances of rays (in window ``sl``) through box ``b``."""
    c = (scene.lo[b] + scene.hi[b]) * 0.5
    h = (scene.hi[b] - scene.lo[b]) * 0.5
    tn = tf = None
    for a, oa in enumerate((ox, oy, oz)):
        oc = np.float32(c[a]) - (oa if np.ndim(oa) == 0 else oa[sl])
        m = oc * inv[a][sl]
        r = np.float32(h[a]) * ainv[a][sl]
        if tn is None:
            tn, tf = m - r, m + r
        else:
            np.maximum(tn, m - r, out=tn)
            np.minimum(tf, m + r, out=tf)
    return tn, tf


def _cast_soa(scene, ox, oy, oz, dx, dy, dz, windows=None):
    """Nearest hit (distance, face id) of rays given as separate component arrays of equal shape."""
    inv_x, ainv_x = _prep_dirs(dx)
    inv_y, ainv_y = _prep_dirs(dy)
    inv_z, ainv_z = _prep_dirs(dz)
    inv, ainv = (inv_x, inv_y, inv_z), (ainv_x, ainv_y, ainv_z)
    best = np.full(dx.shape, np.inf, np.float32)
    bbox = np.full(dx.shape, -1, np.int32)
    full = (slice(None),) * dx.ndim
    for b in range(scene.num_boxes):
        sl = full if windows is None else windows[b]
        if sl is None:
            continue
        tn, tf = _slabs(scene, b, ox, oy, oz, inv, ainv, sl)
        bv = best[sl]
        hit = (tn <= tf) & (tn > 1e-4) & (tn < bv)
        bv[hit] = tn[hit]
        bbox[sl][hit] = b
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = -oz / dz
    g = (dz < 0) & (tg > 0) & (tg < best)
    best[g] = tg[g]
    face = np.full(dx.shape, SKY, np.int32)
    gi = np.flatnonzero(g)
    if len(gi):
        gx = (ox if np.ndim(ox) == 0 else ox.ravel()[gi]) + tg.ravel()[gi] * dx.ravel()[gi]
        gy = (oy if np.ndim(oy) == 0 else oy.ravel()[gi]) + tg.ravel()[gi] * dy.ravel()[gi]
        outer = np.maximum(np.abs(gx), np.abs(gy)) >= INNER_HALF
        face.ravel()[gi] = scene.ground_face + outer
    hb = np.flatnonzero((~g) & (bbox >= 0))
    if len(hb):
        b = bbox.ravel()[hb]
        t = best.ravel()[hb]
        dist = np.empty((6, len(hb)), np.float32)
        for a, (oa, da) in enumerate(((ox, dx), (oy, dy), (oz, dz))):
            pa = (oa if np.ndim(oa) == 0 else oa.ravel()[hb]) + t * da.ravel()[hb]
            dist[2 * a] = np.abs(pa - scene.lo[b, a])
            dist[2 * a + 1] = np.abs(pa - scene.hi[b, a])
        face.ravel()[hb] = 6 * b + np.argmin(dist, axis=0)
    best[face == SKY] = np.inf
    return best, face


def cast_rays(scene: Scene, origins, dirs):
    """First hit of each ray: (distance along the unit direction, face id, -1 for sky)."""
    d = np.asarray(dirs, np.float32).reshape(-1, 3)
    o = np.asarray(origins, np.float32)
    if o.ndim == 1:
        ox, oy, oz = (np.float32(v) for v in o)
    else:
        o = np.broadcast_to(o.reshape(-1, 3), d.shape)
        ox, oy, oz = (np.ascontiguousarray(o[:, a]) for a in range(3))
    return _cast_soa(scene, ox, oy, oz, *(np.ascontiguousarray(d[:, a]) for a in range(3)))


def _occluded(scene, P, D, maxdist):
    """Whether anything lies on the segment from each point P along unit D up to ``maxdist``."""
    P = np.asarray(P, np.float32)
    D = np.asarray(D, np.float32)
    ox, oy, oz = (np.ascontiguousarray(P[:, a]) for a in range(3))
    inv, ainv = zip(*(_prep_dirs(np.ascontiguousarray(D[:, a])) for a in range(3)))
    occ = np.zeros(len(P), bool)
    full = (slice(None),)
    for b in range(scene.num_boxes):
        tn, tf = _slabs(scene, b, ox, oy, oz, inv, ainv, full)
        occ |= (tn <= tf) & (tf > 1e-3) & (tn < maxdist)
    return occ


def _bilinear_lm(scene, face, u_m, v_m, table):
    sp = np.where(face > scene.ground_face, 4 * LIGHTMAP_TEXEL, LIGHTMAP_TEXEL).astype(np.float32)
    bottom = (face % 6 == 4) & (face < scene.ground_face)
    if bottom.any():
        sp[bottom] = scene.face_size[face[bottom]].max(axis=1)
    x = u_m / sp
    y = v_m / sp
    w = scene.lm_w[face]
    h = scene.lm_h[face]
    x0 = np.clip(np.floor(x), 0, w - 2).astype(np.int64)
    y0 = np.clip(np.floor(y), 0, h - 2).astype(np.int64)
    fx = np.clip(x - x0, 0, 1).astype(np.float32)
    fy = np.clip(y - y0, 0, 1).astype(np.float32)
    i00 = scene.lm_base[face] + y0 * w + x0
    if table.ndim == 2:
        fx, fy = fx[:, None], fy[:, None]
    return ((table[i00] * (1 - fx) + table[i00 + 1] * fx) * (1 - fy)
            + (table[i00 + w] * (1 - fx) + table[i00 + w + 1] * fx) * fy)


def _sample_texture(scene, face, u_m, v_m, footprint):
    """Trilinear mip-mapped lookup of (RGB albedo, emission) at face coordinates in metres, 0..1."""
    texel = scene.face_texel[face]
    uu = u_m / texel
    vv = v_m / texel
    nlev = scene.level_base.shape[1]
    lod = np.clip(np.log2(np.maximum(footprint / texel, 1e-6)), 0, nlev - 1)
    l0 = lod.astype(np.int64)
    wl = (lod - l0).astype(np.float32)
    l1 = np.minimum(l0 + 1, nlev - 1)
    out = np.zeros((len(face), 4), np.float32)
    for lev, wgt in ((l0, 1 - wl), (l1, wl)):
        scale = np.exp2(-lev).astype(np.float32)
        x = uu * scale - 0.5
        y = vv * scale - 0.5
        x0 = np.floor(x)
        y0 = np.floor(y)
        fx = x - x0
        fy = y - y0
        w = scene.level_w[face, lev]
        h = scene.level_h[face, lev]
        base = scene.level_base[face, lev]
        xi = x0.astype(np.int64)
        yi = y0.astype(np.int64)
        xi0 = np.clip(xi, 0, w - 1)
        xi1 = np.clip(xi + 1, 0, w - 1)
        yi0 = np.clip(yi, 0, h - 1) * w + base
        yi1 = np.clip(yi + 1, 0, h - 1) * w + base
        a = scene.atlas
        for idx, wt in ((yi0 + xi0, (1 - fx) * (1 - fy)), (yi0 + xi1, fx * (1 - fy)),
                        (yi1 + xi0, (1 - fx) * fy), (yi1 + xi1, fx * fy)):
            tap = a[idx].view(np.uint8).reshape(-1, 4)
            out += tap * (wt * wgt * np.float32(1 / 255))[:, None]
    return out


def _shade(scene, origin, dx, dy, dz, dist, face, pixel_angle, condition):
    """RGB of each ray (1-D arrays): day = sun with baked shadows + sky; night = ambient, lamps, windows."""
    n = len(dx)
    col = np.empty((n, 3), np.float32)
    sky = face == SKY
    if sky.any():
        up = np.clip(dz[sky], 0, 1)[:, None]
        if condition == "night":
            col[sky] = NIGHT_HORIZON * (1 - up) + NIGHT_ZENITH * up
        else:
            up = np.sqrt(up)
            col[sky] = DAY_HORIZON * (1 - up) + DAY_ZENITH * up
    ii = np.flatnonzero(~sky)
    if len(ii) == 0:
        return col
    f = face[ii]
    r = dist[ii]
    ddx, ddy, ddz = dx[ii], dy[ii], dz[ii]
    px = origin[0] + r * ddx
    py = origin[1] + r * ddy
    pz = origin[2] + r * ddz
    nrm = scene.face_normal[f]
    cos = np.abs(nrm[:, 0] * ddx + nrm[:, 1] * ddy + nrm[:, 2] * ddz)
    ua = scene.face_ua[f]
    va = scene.face_va[f]
    u_m = ua[:, 0] * px + ua[:, 1] * py + ua[:, 2] * pz + ua[:, 3]
    v_m = va[:, 0] * px + va[:, 1] * py + va[:, 2] * pz + va[:, 3]
    footprint = r * pixel_angle / np.maximum(cos, 0.02) ** 0.7
    tex = _sample_texture(scene, f, u_m, v_m, footprint)
    alb = tex[:, :3]
    if condition == "night":
        light = _bilinear_lm(scene, f, u_m, v_m, scene.lm_night) + NIGHT_AMBIENT
        c = alb * alb * light + (tex[:, 3:4] ** 1.5) * WINDOW_COLOR * (0.35 + 0.65 * alb)
        fog = np.exp(-r / 180.0)[:, None]
        col[ii] = c * fog + NIGHT_HORIZON * (1 - fog)
    else:
        sun = _bilinear_lm(scene, f, u_m, v_m, scene.lm_day)
        c = alb * (0.5 + 0.55 * sun)[:, None]
        fog = np.exp(-r / 400.0)[:, None]
        col[ii] = c * fog + DAY_HORIZON * (1 - fog)
    return col


def _box_windows(scene, R, t, K, width, height):
    """Per box, the (rows, cols) slice of the image it can cover, None if off-screen."""
    out = []
    full = (slice(0, height), slice(0, width))
    for lo, hi in zip(scene.lo, scene.hi):
        c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        pc = c @ R.T + t
        if np.any(pc[:, 2] < 0.05):
            out.append(None if np.all(pc[:, 2] < 0) else full)
            continue
        uv = pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        x0, y0 = np.floor(uv.min(0)).astype(int) - 1
        x1, y1 = np.ceil(uv.max(0)).astype(int) + 1
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
        out.append((slice(y0, y1), slice(x0, x1)) if x0 < x1 and y0 < y1 else None)
    return out


def render_view(scene: Scene, R, t, K, width: int, height: int, condition: str = "day", rng=None,
                return_depth: bool = False, return_ids: bool = False):
    """Render the scene from world-to-camera pose (R, t) with pinhole K as an (H, W, 3) uint8 RGB image.

    Geometry edges are 2x2 supersampled and textures trilinearly mip-mapped. ``condition`` is "day" or
    "night" (dark, colour cast, lamps, noise); ``rng`` drives exposure and noise (default: seed 0).
    With ``return_depth``/``return_ids`` also returns the camera-frame z depth of each pixel centre
    (inf for sky) and the face id map (see :class:`Scene`).
    """
    if condition not in ("day", "night"):
        raise ValueError(f"unknown condition {condition!r}")
    rng = np.random.default_rng(0) if rng is None else rng
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).reshape(3)
    K = np.asarray(K, np.float64)
    C = -R.T @ t
    o = tuple(np.float32(v) for v in C)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    pixel_angle = np.float32(1.0 / np.sqrt(fx * fy))
    Rf = R.astype(np.float32)

    def directions(xc, yc):
        norm = np.sqrt(xc * xc + yc * yc + 1)
        return [(Rf[0, a] * xc + Rf[1, a] * yc + Rf[2, a]) / norm for a in range(3)], norm

    xc = ((np.arange(width, dtype=np.float64) + 0.5 - cx) / fx).astype(np.float32)[None, :]
    yc = ((np.arange(height, dtype=np.float64) + 0.5 - cy) / fy).astype(np.float32)[:, None]
    xc, yc = np.broadcast_arrays(xc, yc)
    (dx, dy, dz), norm = directions(xc, yc)
    dist, ids = _cast_soa(scene, *o, dx, dy, dz, _box_windows(scene, R, t, K, width, height))
    col = _shade(scene, o, dx.ravel(), dy.ravel(), dz.ravel(), dist.ravel(), ids.ravel(), pixel_angle, condition)
    edge = np.zeros((height, width), bool)
    dh = ids[:, 1:] != ids[:, :-1]
    dv = ids[1:, :] != ids[:-1, :]
    edge[:, 1:] |= dh
    edge[:, :-1] |= dh
    edge[1:, :] |= dv
    edge[:-1, :] |= dv
    e = np.flatnonzero(edge.ravel())
    if len(e):
        offs = np.array([-0.25, 0.25], np.float32)
        su = np.concatenate([xc.ravel()[e] + du / np.float32(fx) for du in offs for _ in offs])
        sv = np.concatenate([yc.ravel()[e] + dv_ / np.float32(fy) for _ in offs for dv_ in offs])
        (sx, sy, sz), _ = directions(su, sv)
        sd, sf = _cast_soa(scene, *o, sx, sy, sz)
        sc = _shade(scene, o, sx, sy, sz, sd, sf, pixel_angle * 0.5, condition)
        col[e] = sc.reshape(4, len(e), 3).mean(axis=0)
    img = col.reshape(height, width, 3)
    depth = dist / norm
    if condition == "night":
        img = _night_post(scene, img, R, t, K, rng)
    else:
        img = img * np.float32(rng.uniform(0.92, 1.08)) * rng.uniform(0.97, 1.03, 3).astype(np.float32)
        img += rng.normal(0, 1.0 / 255, img.shape).astype(np.float32)
    out = np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)
    extra = []
    if return_depth:
        extra.append(depth)
    if return_ids:
        extra.append(ids)
    return (out, *extra) if extra else out


def _night_post(scene, img, R, t, K, rng):
    """Visible lamp glows, exposure, tone curve, colour cast, slight blur, shot + read noise."""
    h, w = img.shape[:2]
    f = np.sqrt(K[0, 0] * K[1, 1])
    C = -R.T @ t
    for lp in scene.lamps:
        pc = R @ lp + t
        if pc[2] < 0.3:
            continue
        u = K[0, 0] * pc[0] / pc[2] + K[0, 2]
        v = K[1, 1] * pc[1] / pc[2] + K[1, 2]
        sig = max(1.0, f * 0.12 / pc[2])
        rad = 6 * sig
        x0, x1 = int(max(0, u - rad)), int(min(w, u + rad + 1))
        y0, y1 = int(max(0, v - rad)), int(min(h, v + rad + 1))
        if x0 >= x1 or y0 >= y1:
            continue
        dvec = lp - C
        dn = np.linalg.norm(dvec)
        if _occluded(scene, C[None], (dvec / dn)[None], np.array([dn - 0.3]))[0]:
            continue
        gx = (np.arange(x0, x1, dtype=np.float32) + 0.5 - u) ** 2
        gy = (np.arange(y0, y1, dtype=np.float32) + 0.5 - v) ** 2
        r2 = (gy[:, None] + gx[None, :]) / (sig * sig)
        glow = 4.0 * np.exp(-2.0 * r2) + 0.25 * np.exp(-0.125 * r2)
        img[y0:y1, x0:x1] += glow[..., None] * LAMP_COLOR
    exposure = rng.uniform(0.12, 0.45)
    cast = np.array([[1.08, 0.97, 0.82], [0.86, 0.96, 1.18]][int(rng.integers(0, 2))], np.float32)
    cast = cast * rng.uniform(0.95, 1.05, 3).astype(np.float32)
    lin = np.clip(img * np.float32(exposure) * cast, 0, 4)
    lin = lin / (1 + lin * 0.35)
    disp = np.power(lin, np.float32(1 / 2.2))
    disp = cv2.GaussianBlur(disp, (0, 0), NIGHT_BLUR)
    sd = np.sqrt(NIGHT_SHOT * np.clip(disp, 0, 1) + np.float32(NIGHT_READ) ** 2)
    return disp + sd * rng.standard_normal(disp.shape, dtype=np.float32)
