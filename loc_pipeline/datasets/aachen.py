"""Aachen Day-Night v1.0 (NVM reference model) and v1.1 (COLMAP reference model) as one localization split.

Layout (hloc, see ``datasets/download.py``): ``images_upright/{db,query,...}``, ``queries/{day,night}_time_queries_
with_intrinsics.txt``; v1.0 ``3D-models/aachen_cvpr2018_db.nvm`` + ``3D-models/database_intrinsics.txt``,
v1.1 ``3D-models/aachen_v_1_1/{cameras,images,points3D}.bin``. The NVM is converted once into ``work_dir``.
Query ground truth is withheld by the benchmark: accuracy comes from submitting the poses (``submission.py``).
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import pycolmap

from ..formats.io import parse_retrieval, read_poses, write_pairs
from . import layout, nvm
from .base import AACHEN_THRESHOLDS, DatasetError, Split

logger = logging.getLogger("loc_pipeline")

CONVERTER_VERSION = 1
NUM_COVISIBLE = 20
MAX_EXHAUSTIVE_DB = 200

VERSIONS = {
    "aachen": {
        "nvm": "3D-models/aachen_cvpr2018_db.nvm",
        "intrinsics": ("3D-models/database_intrinsics.txt",),
        "model": None,
        "default_dir": "datasets/aachen",
    },
    "aachen_v1.1": {
        "nvm": "3D-models/aachen_v_1_1/aachen_v_1_1.nvm",
        "intrinsics": ("3D-models/aachen_v_1_1/database_intrinsics_v1_1.txt",
                       "3D-models/database_intrinsics_v1_1.txt"),
        "model": "3D-models/aachen_v_1_1",
        "default_dir": "datasets/aachen_v1.1",
    },
}

BASE_URL = "https://data.ciirc.cvut.cz/public/projects/2020VisualLocalization/Aachen-Day-Night/"

NO_GT_MESSAGE = (
    "Aachen Day-Night query poses are withheld: this run has no accuracy table. Accuracy comes from the "
    "visuallocalization.net benchmark server: write the poses with `--submission FILE` (one line per query, "
    "'basename.jpg qw qx qy qz tx ty tz', world-to-camera), upload FILE under Submit for '{benchmark}', and "
    "keep the entry private (untick 'make visible') unless you mean to publish it. The server reports the "
    "share of day and night queries within (0.25 m, 2°) / (0.5 m, 5°) / (5 m, 10°)."
)


def download_instructions(name: str, root: Path) -> str:
    """How to obtain the dataset into ``root`` (hloc's instructions)."""
    exclude = ',aachen_v1_1.zip' if name == "aachen" else ""
    text = (f"download Aachen Day-Night{' v1.1' if name != 'aachen' else ''} into {root}:\n"
            f"  python -m loc_pipeline.datasets.download {name} --dest {root}\n"
            f"or by hand (hloc's instructions):\n"
            f"  wget -r -np -nH -R \"index.html*{exclude}\" --cut-dirs=4 {BASE_URL} -P {root}\n"
            f"  unzip {root}/images/database_and_query_images.zip -d {root}\n")
    if name != "aachen":
        text += f"  unzip {root}/aachen_v1_1.zip -d {root}\n"
    return text + (f"then pass --data-dir {root} (expected: {root}/images_upright/, {root}/queries/, "
                   f"{root}/3D-models/)")


def _missing(name: str, root: Path, what: str) -> DatasetError:
    return DatasetError(f"{name}: {what}; {download_instructions(name, root)}")


def _stamp(*paths: Path | None) -> dict:
    info = {"converter": CONVERTER_VERSION}
    for p in paths:
        if p is not None and Path(p).exists():
            st = Path(p).stat()
            info[str(Path(p).resolve())] = [st.st_size, int(st.st_mtime)]
    return info


def convert_nvm(nvm_path: Path, intrinsics: Path | None, image_dir: Path, out_dir: Path) -> Path:
    """``nvm.nvm_to_colmap`` into ``out_dir``, reused while the NVM and intrinsics files are unchanged."""
    out_dir = Path(out_dir)
    stamp_file = out_dir / "converted_from.json"
    stamp = _stamp(nvm_path, intrinsics)
    if (out_dir / "images.bin").exists() and stamp_file.exists():
        try:
            if json.loads(stamp_file.read_text()) == stamp:
                return out_dir
        except ValueError:
            pass
    nvm.nvm_to_colmap(nvm_path, intrinsics, image_dir, out_dir)
    stamp_file.write_text(json.dumps(stamp, indent=1))
    return out_dir


def covisibility_pairs(reference: Path, out: Path, num_matched: int, nvm_path: Path | None = None) -> Path:
    """hloc's pairs-db-covisN from the NVM tracks (fast) or the COLMAP model's; reused while the source is unchanged."""
    stamp_file = out.with_name(out.name + ".json")
    stamp = {**_stamp(nvm_path if nvm_path is not None else Path(reference) / "images.bin",
                      Path(reference) / "points3D.bin"), "num_matched": num_matched}
    if out.exists() and stamp_file.exists():
        try:
            if json.loads(stamp_file.read_text()) == stamp:
                return out
        except ValueError:
            pass
    if nvm_path is not None:
        model = nvm.read_nvm(nvm_path)[0]
        pairs = model.covisibility_pairs(num_matched)
    else:
        rec = pycolmap.Reconstruction(str(reference))
        names = {i: im.name for i, im in rec.images.items()}
        counts: dict[int, dict[int, int]] = {i: {} for i in names}
        for point in rec.points3D.values():
            ids = sorted({el.image_id for el in point.track.elements})
            for a in ids:
                row = counts[a]
                for b in ids:
                    if a != b:
                        row[b] = row.get(b, 0) + 1
        pairs = []
        for i in sorted(names):
            best = sorted(counts[i].items(), key=lambda kv: (-kv[1], kv[0]))[:num_matched]
            pairs += [(names[i], names[j]) for j, _ in best]
    logger.info("aachen: %d covisibility pairs (top %d) -> %s", len(pairs), num_matched, out)
    write_pairs(out, pairs)
    stamp_file.write_text(json.dumps(stamp, indent=1))
    return out


def _first_existing(root: Path, candidates) -> Path | None:
    return next((root / c for c in candidates if (root / c).exists()), None)


def prepare(name: str, data_dir: Path, work_dir: Path, **options) -> list[Split]:
    """The Aachen split of ``data_dir``: reference model, day/night queries, db pairs, query pairs, no GT.

    Options: ``gt`` (poses file, results format), ``pairs_db`` (replaces the covisibility-20 pairs),
    ``pairs_loc`` (retrieval pairs, e.g. hloc's pairs-query-netvlad50.txt; required above
    ``MAX_EXHAUSTIVE_DB`` db images, else every query is paired with every db image).
    """
    if name not in VERSIONS:
        raise DatasetError(f"unknown Aachen version '{name}'; available: {', '.join(VERSIONS)}")
    root = Path(data_dir or VERSIONS[name]["default_dir"])
    work_dir = Path(work_dir)
    image_dir = _check_layout(name, root)
    reference, tracks_from_nvm = _reference(name, root, image_dir, work_dir)
    db_names = _db_names(name, root, reference, image_dir)
    queries, conditions = _queries(name, root, image_dir)
    pairs_db = options.get("pairs_db")
    if pairs_db is not None:
        if not Path(pairs_db).exists():
            raise DatasetError(f"option pairs_db: {pairs_db} not found")
        pairs_db = Path(pairs_db)
    elif len(db_names) > NUM_COVISIBLE + 1:
        pairs_db = covisibility_pairs(reference, work_dir / f"{name}-pairs-db-covis{NUM_COVISIBLE}.txt",
                                      NUM_COVISIBLE, tracks_from_nvm)
    pairs_loc = _pairs_loc(name, options.get("pairs_loc"), queries, db_names, image_dir)
    gt = read_poses(Path(options["gt"])) if options.get("gt") is not None else None
    extra = {"version": name, "data_dir": str(root)}
    if gt is None:
        benchmark = "Aachen Day-Night" if name == "aachen" else "Aachen Day-Night v1.1"
        extra["no_gt_message"] = NO_GT_MESSAGE.format(benchmark=benchmark)
    logger.info("%s: %d db images, %d queries (%s), reference %s", name, len(db_names), len(queries),
                ", ".join(f"{sum(c == k for c in conditions.values())} {k}" for k in sorted(set(conditions.values()))),
                reference)
    return [Split(name=name, image_dir=image_dir, reference_model=Path(reference), db_names=db_names,
                  queries=queries, conditions=conditions, gt=gt, thresholds=AACHEN_THRESHOLDS,
                  pairs_db=pairs_db, pairs_loc=pairs_loc, extra=extra)]


def _check_layout(name: str, root: Path) -> Path:
    """The image folder of hloc's Aachen layout under ``root``; the first missing piece refused by name."""
    if not root.exists():
        raise _missing(name, root, f"dataset folder {root} not found")
    image_dir = root / "images_upright"
    if not image_dir.is_dir():
        legacy = root / "images" / "images_upright"
        hint = f" (found {legacy}: move it to {image_dir}, hloc's layout since 2023)" if legacy.is_dir() else ""
        raise _missing(name, root, f"image folder {image_dir} not found{hint}")
    if not list((root / "queries").glob("*_time_queries_with_intrinsics.txt")):
        raise _missing(name, root, f"no {root}/queries/*_time_queries_with_intrinsics.txt query list")
    return image_dir


def _reference(name: str, root: Path, image_dir: Path, work_dir: Path) -> tuple[Path, Path | None]:
    """The COLMAP reference model (converted from the NVM file when there is none) and the NVM file whose tracks
    give the covisibility pairs (None for a COLMAP model)."""
    spec = VERSIONS[name]
    nvm_path = root / spec["nvm"]
    model_dir = root / spec["model"] if spec["model"] else None
    if model_dir is not None and ((model_dir / "images.bin").exists() or (model_dir / "images.txt").exists()):
        return model_dir, None
    if nvm_path.exists():
        intrinsics = _first_existing(root, spec["intrinsics"])
        return convert_nvm(nvm_path, intrinsics, image_dir, work_dir / f"{name}-reference"), nvm_path
    wanted = f"{model_dir}/images.bin or {nvm_path}" if model_dir else str(nvm_path)
    raise _missing(name, root, f"reference model not found ({wanted})")


def _db_names(name: str, root: Path, reference: Path, image_dir: Path) -> list[str]:
    rec = pycolmap.Reconstruction(str(reference))
    db_names = sorted(im.name for im in rec.images.values())
    if not db_names:
        raise DatasetError(f"{reference}: reference model has no images")
    absent = [n for n in db_names if not (image_dir / n).exists()]
    if absent:
        raise _missing(name, root, f"{len(absent)} of {len(db_names)} database images of {reference} are missing "
                                   f"from {image_dir} (e.g. {absent[0]})")
    return db_names


def _queries(name: str, root: Path, image_dir: Path) -> tuple[list, dict[str, str]]:
    queries, conditions = layout.read_queries(root)
    absent = [q for q, _ in queries if not (image_dir / q).exists()]
    if absent:
        raise _missing(name, root, f"{len(absent)} of {len(queries)} query images are missing from {image_dir} "
                                   f"(e.g. {absent[0]})")
    basenames = [q.split("/")[-1] for q, _ in queries]
    if len(set(basenames)) != len(basenames):
        dup = next(b for b in basenames if basenames.count(b) > 1)
        raise DatasetError(f"{root}/queries: two queries share the basename {dup}; the results format cannot "
                           "tell them apart")
    return queries, conditions


def _pairs_loc(name: str, pairs_loc, queries: list, db_names: list[str], image_dir: Path) -> Path | None:
    """The retrieval pairs file, checked to cover every query; None (exhaustive) only for small maps."""
    if pairs_loc is not None:
        pairs_loc = Path(pairs_loc)
        if not pairs_loc.exists():
            raise DatasetError(f"option pairs_loc: {pairs_loc} not found")
        retrieved = parse_retrieval(pairs_loc)
        without = [q for q, _ in queries if q not in retrieved]
        if without:
            raise DatasetError(f"option pairs_loc: {pairs_loc} has no pairs for {len(without)} of {len(queries)} "
                               f"queries (e.g. {without[0]}); names must be relative to {image_dir}")
        return pairs_loc
    if len(db_names) > MAX_EXHAUSTIVE_DB:
        raise DatasetError(
            f"{name}: {len(db_names)} database images is too many to pair every query with every one; give a "
            "retrieval pairs file with --pairs-loc (config key pairs.loc.file), e.g. hloc's "
            f"pairs/{'aachen' if name == 'aachen' else 'aachen_v1.1'}/pairs-query-netvlad50.txt from the "
            "Hierarchical-Localization repository")
    return None
