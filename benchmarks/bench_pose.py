"""MCLoc pose-refinement benchmark: convergence matrices, timings, maupertuis before/after.

Convergence matrix (like thesis Fig. 7.9): for each initial (translation, rotation) error, the
median final errors over ``--trials`` random initialisations and the share that converged.

* mesh: the cow, ground truth rendered and changed in appearance; translation errors as a share
  of the camera-to-object distance (10/25/50 %), rotation 5/10/20 degrees; converged = below
  2 % of the distance and 2 degrees.
* town: street-level views of the procedural town, horizontal offsets 1/2/5 m, rotation
  5/10/20 degrees; converged = below 0.25 m and 2 degrees.

Also: renders per second, the time per step split into rendering / features / scoring, the
end-to-end refine time with the preset, and the real maupertuis drone photos against their
sparse COLMAP point cloud (1039 splats) from 10 % of the scene extent, at several splat sizes.

    .venv/bin/python benchmarks/bench_pose.py --trials 3 --out pose_bench.json
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image, ImageFilter

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import cpu_identity  # noqa: E402

from services.common.geometry import Camera, Pose, axis_angle_to_matrix, pose_errors, random_unit_vectors  # noqa: E402
from services.common.images import read_image_file  # noqa: E402
from services.pose.colmap import read_colmap_cameras, read_colmap_images, read_colmap_points  # noqa: E402
from services.pose.features import DenseFeatures  # noqa: E402
from services.pose.mcloc import Preset, get_preset, refine  # noqa: E402
from services.pose.render import PointCloudScene, gl_renderer, load_scene  # noqa: E402
from services.pose.town import STREET_CAMERA, generate_town, street_pose  # noqa: E402


def change_appearance(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    image = rgb.astype(np.float64) * 1.2 * np.array([1.0, 0.92, 0.8]) + 12.0 + rng.normal(0.0, 8.0, rgb.shape)
    return np.asarray(Image.fromarray(np.clip(image, 0, 255).astype(np.uint8)).filter(ImageFilter.GaussianBlur(1.0)))


def turned(rng: np.random.Generator, degrees: float) -> np.ndarray:
    return axis_angle_to_matrix(random_unit_vectors(rng, 1), np.radians([degrees]))[0]


def run_case(query, camera, truth, init, scene, preset, seed, **kwargs):
    result = refine(query, camera, init, scene, preset=preset, seed=seed, **kwargs)
    translation, rotation = pose_errors(result.pose, truth)
    return translation, rotation, result


def summarise_cell(rows, unit_scale, t_ok, r_ok):
    t = np.array([r[0] for r in rows]) / unit_scale
    r = np.array([r[1] for r in rows])
    return {
        "median_t": float(np.median(t)),
        "median_r_deg": float(np.median(r)),
        "converged": float(np.mean((t < t_ok) & (r < r_ok))),
        "trials": len(rows),
    }


def mesh_matrix(args, timings):
    scene = load_scene(args.data / "meshes" / "cow" / "cow.obj", up=(0, 1, 0))
    camera = Camera.pinhole(320, 240, 300.0)
    distance = 0.6 * scene.extent
    direction = np.array([0.5, 0.4, 1.0]) / np.linalg.norm([0.5, 0.4, 1.0])
    truth = Pose.look_at(scene.origin + direction * distance, scene.origin, scene.up)
    rng = np.random.default_rng(0)
    query = change_appearance(scene.render(camera, truth).color[0], rng)
    cells = {}
    for fraction in (0.10, 0.25, 0.50):
        for degrees in (5.0, 10.0, 20.0):
            rows = []
            for trial in range(args.trials):
                init = truth.offset(rng, fraction * distance, degrees)
                t, r, result = run_case(
                    query, camera, truth, init, scene, args.preset, trial, scale=distance / 10, vertical_ratio=1.0
                )
                rows.append((t, r))
                timings.append(result)
            cells[f"{int(fraction * 100)}%/{int(degrees)}deg"] = summarise_cell(rows, distance, 0.02, 2.0)
            print(f"mesh {fraction:.0%} {degrees:.0f} deg: {cells[list(cells)[-1]]}", flush=True)
    return {
        "scene": "cow.obj",
        "distance": distance,
        "units": "fraction of camera-to-object distance",
        "success": "< 2% and < 2 deg",
        "cells": cells,
    }


def town_case(town, scene, rng, trial, metres, degrees):
    """A street-level query (appearance changed), its true pose and an init ``metres`` off
    horizontally and turned by ``degrees``."""
    start, end = town.streets[trial % len(town.streets)]
    x, y = start + (end - start) * rng.uniform(0.1, 0.9)
    along = 0.0 if np.allclose(start[0], end[0]) else 90.0
    heading = along + rng.choice([0.0, 180.0]) + rng.uniform(-30, 30)
    truth = street_pose(x, y, heading, 1.6 + rng.uniform(-0.1, 0.2), rng.uniform(-3, 3))
    query = change_appearance(scene.render(STREET_CAMERA, truth).color[0], rng)
    angle = rng.uniform(0, 2 * np.pi)
    init = truth.moved(np.array([np.cos(angle), np.sin(angle), 0.0]) * metres, turned(rng, degrees))
    return query, truth, init


def town_matrix(args, timings):
    town = generate_town(seed=0)
    scene = town.scene()
    rng = np.random.default_rng(1)
    cells = {}
    for metres in (1.0, 2.0, 5.0):
        for degrees in (5.0, 10.0, 20.0):
            rows = []
            for trial in range(args.trials):
                query, truth, init = town_case(town, scene, rng, trial, metres, degrees)
                t, r, result = run_case(query, STREET_CAMERA, truth, init, scene, args.preset, trial)
                rows.append((t, r))
                timings.append(result)
            cells[f"{metres:g}m/{int(degrees)}deg"] = summarise_cell(rows, 1.0, 0.25, 2.0)
            print(f"town {metres:g} m {degrees:.0f} deg: {cells[list(cells)[-1]]}", flush=True)
    return {"scene": "procedural town seed 0", "units": "metres", "success": "< 0.25 m and < 2 deg", "cells": cells}


def speed_comparison(args):
    """The town protocol (by default 1-2 m, 5-10 deg) with every configuration on every case, interleaved
    (case by case), so load changes hit them alike: errors, wall and CPU time, the step split."""
    extractors = {
        "torch": DenseFeatures("efficientnet_lite0", runtime="torch"),
        "openvino": DenseFeatures("efficientnet_lite0", runtime="openvino"),
        # the whole batch as one inference over every core: the OpenVINO configuration before
        "openvino-1stream": DenseFeatures("efficientnet_lite0", runtime="openvino", streams=1),
    }
    configs = {spec: parse_config(spec) for spec in args.speed_configs}
    town = generate_town(seed=0)
    scene = town.scene()
    rng = np.random.default_rng(args.case_seed)
    inits = [tuple(map(float, init.split(":"))) for init in args.speed_inits]
    cases = [
        (trial, metres, degrees, *town_case(town, scene, rng, trial, metres, degrees))
        for metres, degrees in inits
        for trial in range(args.trials)
    ]
    for preset, runtime in configs.values():  # warm-up: OpenVINO converts one graph per stage size
        refine(cases[0][3], STREET_CAMERA, cases[0][5], scene, preset=preset, extractor=extractors[runtime])
    rows = {spec: [] for spec in configs}
    for trial, metres, degrees, query, truth, init in cases:
        for spec, (preset, runtime) in configs.items():
            cpu_started = time.process_time()
            result = refine(query, STREET_CAMERA, init, scene, preset=preset, seed=trial, extractor=extractors[runtime])
            cpu_s = time.process_time() - cpu_started
            t, r = pose_errors(result.pose, truth)
            rows[spec].append({"t": t, "r": r, "cpu_s": cpu_s, "result": result})
            print(
                f"speed {spec} {metres:g} m {degrees:g} deg: {t:.3f} m {r:.2f} deg {result.elapsed_s:.2f} s "
                f"(CPU {cpu_s:.2f} s, {result.renders} renders, load {os.getloadavg()[0]:.1f})",
                flush=True,
            )
    protocol = f"town seed 0, case seed {args.case_seed}, inits (m:deg) " + " ".join(args.speed_inits)
    out = {"cases": len(cases), "protocol": protocol, "configs": {}}
    for spec, runs in rows.items():
        t = np.array([run["t"] for run in runs])
        r = np.array([run["r"] for run in runs])
        out["configs"][spec] = {
            "preset": configs[spec][0].name,
            "runtime": configs[spec][1],
            "max_renders": configs[spec][0].max_renders,
            "median_t_m": float(np.median(t)),
            "median_r_deg": float(np.median(r)),
            "converged": int(((t < 0.25) & (r < 2.0)).sum()),
            "cpu_s": {"median": float(np.median([run["cpu_s"] for run in runs]))},
            **step_timings([run["result"] for run in runs]),
            "stage_ms_per_step": stage_split([run["result"] for run in runs]),
            "cases": [
                {
                    "t_m": run["t"],
                    "r_deg": run["r"],
                    "refine_s": run["result"].elapsed_s,
                    "cpu_s": run["cpu_s"],
                    "renders": run["result"].renders,
                    "steps": [h.steps for h in run["result"].stages],
                    "ended_by": [h.ended_by for h in run["result"].stages],
                }
                for run in runs
            ],
        }
    return out


# what the speed part can run the features on (speed_comparison builds one extractor each)
SPEED_RUNTIMES = ("torch", "openvino", "openvino-1stream")


def parse_config(spec: str) -> tuple[Preset, str]:
    """``PRESET:RUNTIME[:FIELD=VALUE,...]``: a preset, its runtime, and fields changed for this run
    (``settle_steps=0``; a stage's as ``stage3.resolution=192``, counted from 1), so a schedule can
    be measured beside the preset it comes from without becoming a preset."""
    preset_name, runtime, *changes = spec.split(":", 2)
    if runtime not in SPEED_RUNTIMES:
        raise SystemExit(f"--speed-configs {spec}: runtime {runtime!r} is not one of {SPEED_RUNTIMES}")
    preset = get_preset(preset_name)
    for change in changes[0].split(",") if changes else []:
        field, value = change.split("=", 1)
        value = ast.literal_eval(value)
        if field.startswith("stage"):
            number, stage_field = field[len("stage") :].split(".", 1)
            stages = list(preset.stages)
            stages[int(number) - 1] = dataclasses.replace(stages[int(number) - 1], **{stage_field: value})
            preset = dataclasses.replace(preset, stages=tuple(stages))
        else:
            preset = dataclasses.replace(preset, **{field: value})
    return preset, runtime


def render_throughput(args):
    out = {}
    cow = load_scene(args.data / "meshes" / "cow" / "cow.obj", up=(0, 1, 0))
    town = generate_town(seed=0).scene()
    views = {
        "cow (5.9k triangles)": (cow, Pose.look_at(cow.origin + [0.0, 0.5, 1.5], cow.origin, cow.up)),
        f"town ({town.triangle_count} triangles)": (town, street_pose(-21.0, -30.0, 0.0)),
    }
    for name, (scene, pose) in views.items():
        for long_side in (128, 224, 320):
            camera = STREET_CAMERA.scaled_to(long_side)
            poses = [pose] * 16
            scene.render(camera, poses)
            started = time.perf_counter()
            repeats = 5
            for _ in range(repeats):
                scene.render(camera, poses)
            seconds = (time.perf_counter() - started) / (repeats * 16)
            out[f"{name} {camera.width}x{camera.height}"] = {"ms_per_view": 1000 * seconds, "views_per_s": 1 / seconds}
    return out


def step_timings(results):
    steps = sum(r.steps for r in results)
    render = sum(h.render_s for r in results for h in r.stages)
    features = sum(h.features_s for r in results for h in r.stages)
    scoring = sum(h.scoring_s for r in results for h in r.stages)
    renders = sum(r.renders for r in results)
    elapsed = [r.elapsed_s for r in results]
    return {
        "refines": len(results),
        "steps": steps,
        "renders": renders,
        "ms_per_step": {
            "render": 1000 * render / steps,
            "features": 1000 * features / steps,
            "scoring": 1000 * scoring / steps,
        },
        "ms_per_render_incl_features": 1000 * (render + features + scoring) / renders,
        "refine_s": {"median": float(np.median(elapsed)), "p90": float(np.percentile(elapsed, 90))},
    }


def stage_split(results):
    """Per stage of the schedule: steps run and the render / features / scoring ms per step."""
    out = []
    for index in range(max(len(r.stages) for r in results)):
        histories = [r.stages[index] for r in results if len(r.stages) > index]
        steps = sum(h.steps for h in histories)
        out.append(
            {
                "level": histories[0].level,
                "resolution": histories[0].resolution,
                "steps": steps,
                **{
                    part: 1000 * sum(getattr(h, f"{part}_s") for h in histories) / max(steps, 1)
                    for part in ("render", "features", "scoring")
                },
            }
        )
    return out


def maupertuis(args):
    folder = args.data / "maupertuis" / "reconstruction"
    cameras = read_colmap_cameras(folder / "cameras.txt")
    images = read_colmap_images(folder / "images.txt")
    _, xyz, rgb = read_colmap_points(folder / "points3D.txt")
    base = PointCloudScene(xyz, rgb)
    rng = np.random.default_rng(2)
    out = {"points": len(xyz), "default_radius": base.radius, "extent": base.extent, "runs": []}
    for radius_factor in (1.0, 3.0, 8.0):
        scene = PointCloudScene(xyz, rgb, radius=base.radius * radius_factor, max_size_px=256.0)
        for image in sorted(images.values(), key=lambda i: i.name)[: args.maupertuis_images]:
            camera = cameras[image.camera_id]
            query = read_image_file(args.data / "maupertuis" / "images" / image.name)
            depth = scene.render(camera.scaled_to(320), image.pose, depth=True).depth[0]
            median_depth = float(np.median(depth[depth > 0]))
            offset = 0.1 * base.extent
            init = image.pose.offset(rng, offset, 5.0)
            result = refine(
                query, camera, init, scene, preset=args.preset, seed=0, scale=median_depth / 10, vertical_ratio=1.0
            )
            before = pose_errors(init, image.pose)
            after = pose_errors(result.pose, image.pose)
            run = {
                "image": image.name,
                "splat_radius": scene.radius,
                "before_m_deg": before,
                "after_m_deg": after,
                "status": result.status,
                "seconds": result.elapsed_s,
            }
            out["runs"].append(run)
            print(f"maupertuis {image.name} radius x{radius_factor:g}: {before} -> {after}", flush=True)
    return out


def markdown(report) -> str:
    lines = []
    for key in ("mesh", "town"):
        if key not in report:
            continue
        block = report[key]
        lines += [
            f"### Convergence: {block['scene']} (success {block['success']}; {args_trials(block)} trials per cell)",
            "",
            "| initial error | median final t | median final rot | converged |",
            "|---|---|---|---|",
        ]
        for cell, v in block["cells"].items():
            t = f"{100 * v['median_t']:.2f} %" if key == "mesh" else f"{v['median_t']:.3f} m"
            lines.append(f"| {cell} | {t} | {v['median_r_deg']:.2f} deg | {100 * v['converged']:.0f} % |")
        lines.append("")
    if "timing" in report:
        t = report["timing"]
        lines += [
            "### Time per step and per refine",
            "",
            "| render | features | scoring | ms/render (all) | refine median | refine p90 |",
            "|---|---|---|---|---|---|",
            f"| {t['ms_per_step']['render']:.0f} ms | {t['ms_per_step']['features']:.0f} ms | "
            f"{t['ms_per_step']['scoring']:.1f} ms | {t['ms_per_render_incl_features']:.1f} | "
            f"{t['refine_s']['median']:.1f} s | {t['refine_s']['p90']:.1f} s |",
            "",
        ]
    if "renders" in report:
        lines += [
            "### Rendering throughput (batches of 16, tiled)",
            "",
            "| scene, size | ms/view | views/s |",
            "|---|---|---|",
        ]
        lines += [f"| {k} | {v['ms_per_view']:.1f} | {v['views_per_s']:.0f} |" for k, v in report["renders"].items()]
        lines.append("")
    if "speed" in report:
        block = report["speed"]
        lines += [
            f"### Speed: {block['protocol']}, {block['cases']} cases, every configuration on each (interleaved)",
            "",
            "| configuration | max renders | median t | median rot | converged | render ms/step | features ms/step "
            "| scoring ms/step | refine p50 | refine p90 | CPU s p50 |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for spec, v in block["configs"].items():
            ms = v["ms_per_step"]
            lines.append(
                f"| {spec} | {v['max_renders']} | {v['median_t_m']:.3f} m | {v['median_r_deg']:.2f} deg | "
                f"{v['converged']}/{block['cases']} | {ms['render']:.0f} | {ms['features']:.0f} | {ms['scoring']:.1f} | "
                f"{v['refine_s']['median']:.2f} s | {v['refine_s']['p90']:.2f} s | {v['cpu_s']['median']:.2f} s |"
            )
        lines.append("")
    if "maupertuis" in report:
        lines += [
            "### maupertuis (real photos vs 1039 splats), init 10 % of extent + 5 deg",
            "",
            "| image | splat radius | before (m, deg) | after (m, deg) |",
            "|---|---|---|---|",
        ]
        for run in report["maupertuis"]["runs"]:
            b, a = run["before_m_deg"], run["after_m_deg"]
            lines.append(
                f"| {run['image']} | {run['splat_radius']:.3f} | {b[0]:.2f}, {b[1]:.1f} | {a[0]:.2f}, {a[1]:.1f} |"
            )
    return "\n".join(lines)


def args_trials(block) -> int:
    return next(iter(block["cells"].values()))["trials"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data", help="the shared/data folder")
    parser.add_argument("--preset", default="cpu", help="refinement preset (default: cpu)")
    parser.add_argument("--trials", type=int, default=3, help="random initialisations per matrix cell")
    parser.add_argument(
        "--parts",
        default="renders,mesh,town,maupertuis",
        help="comma-separated subset of: renders, mesh, town, maupertuis, speed",
    )
    parser.add_argument(
        "--speed-configs",
        nargs="+",
        default=["cpu:torch", "cpu:openvino"],
        help="speed part: PRESET:RUNTIME[:FIELD=VALUE,...] (runtime: openvino, openvino-1stream = the whole "
        "batch on one stream, as before, torch = the reference; fields: the preset's, or stageN.FIELD, "
        "e.g. cpu:openvino:settle_steps=0)",
    )
    parser.add_argument(
        "--speed-inits",
        nargs="+",
        default=["1:5", "1:10", "2:5", "2:10"],
        help="speed part: initial errors METRES:DEGREES (default: the town protocol), --trials cases each",
    )
    parser.add_argument(
        "--case-seed",
        type=int,
        default=3,
        help="speed part: seed of the cases' random places, headings and init offsets (default 3, the set "
        "the presets were chosen on; another seed gives a disjoint set to confirm a choice on)",
    )
    parser.add_argument("--maupertuis-images", type=int, default=4, help="how many of the 4 photos to refine")
    parser.add_argument("--out", type=Path, default=Path("pose_bench.json"), help="JSON report path")
    args = parser.parse_args(argv)
    get_preset(args.preset)
    parts = set(args.parts.split(","))
    report = {
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpu": cpu_identity(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "load_average_at_start": os.getloadavg(),
            "renderer": gl_renderer(),
        },
        "preset": args.preset,
        "trials": args.trials,
        "command": " ".join(sys.argv),
    }
    started = time.perf_counter()
    timings = []
    if "renders" in parts:
        report["renders"] = render_throughput(args)
    if "mesh" in parts:
        report["mesh"] = mesh_matrix(args, timings)
    if "town" in parts:
        report["town"] = town_matrix(args, timings)
    if timings:
        report["timing"] = step_timings(timings)
    if "speed" in parts:
        report["speed"] = speed_comparison(args)
    if "maupertuis" in parts:
        report["maupertuis"] = maupertuis(args)
    report["machine"]["load_average_at_end"] = os.getloadavg()
    report["seconds"] = time.perf_counter() - started
    args.out.write_text(json.dumps(report, indent=2, default=float))
    print(markdown(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
