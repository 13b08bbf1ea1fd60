"""``vibalign restore``, ``demo``, ``calibrate`` and ``benchmark paper``."""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from ._common import (
    BenchMetricOption,
    EchoOption,
    MotionOption,
    NormaliseOption,
    RegionOption,
    SimDeviceOption,
    SimKernelsOption,
    echo_json,
    fail,
    progress_log,
    use_sim_kernels,
    user_errors,
    warn,
)

__all__ = ["register"]


class _Progress:
    """Live display of a restoration (rich on a terminal, plain lines otherwise)."""

    def __init__(self, title: str, *, quiet: bool = False):
        from rich.console import Console

        self.console = Console(stderr=True)
        self.title = title
        self.quiet = quiet
        self.rows: list[tuple[str, ...]] = []
        self.live = None
        if not quiet and self.console.is_terminal:
            from rich.live import Live

            self.live = Live(self._table(), console=self.console, refresh_per_second=8)
            self.live.start()

    def _table(self):
        from rich.table import Table

        table = Table(title=self.title, expand=False)
        for col in ("step", "state", "position", "energy", "move", "note", "truth"):
            table.add_column(col, justify="right" if col not in ("state", "note") else "left")
        for row in self.rows[-14:]:
            table.add_row(*row)
        return table

    def __call__(self, acq, command) -> None:
        truth = ""
        if acq.truth:
            t = acq.truth
            truth = f"{t.get('offset_mm', 0):+.2f} mm / {t.get('rotation_deg', 0):+.2f}°"
        move = f"{acq.command_sent:+.3f}" + (" (clipped)" if acq.clipped else "")
        row = (
            str(acq.index),
            acq.state,
            f"{acq.position:+.3f}",
            f"{acq.energy:.4g}",
            move if command is not None else "",
            acq.note if command is not None else "final check",
            truth,
        )
        self.rows.append(row)
        if self.quiet:
            return
        if self.live is not None:
            self.live.update(self._table())
        else:
            print(f"{self.title}: " + "  ".join(row), file=sys.stderr)

    def close(self) -> None:
        if self.live is not None:
            self.live.stop()
            self.live = None


def _record_sink(path: Path):
    try:
        from ..session import H5SessionWriter
    except ImportError:
        raise fail("--record needs the session writer (vibalign.session.H5SessionWriter)") from None
    return H5SessionWriter(path)


def register(app: typer.Typer) -> None:
    """Add this group's commands to ``app``."""

    @app.command("restore")
    @user_errors
    def restore_cmd(
        world: Annotated[str, typer.Option("--world", help="sim, ur or ros.")] = "sim",
        axis: Annotated[
            str,
            typer.Option(
                "--axis", help="translation (mm), rotation (deg) or both (an unknown combination)."
            ),
        ] = "translation",
        config: Annotated[
            Path | None, typer.Option("--config", help="TOML from vibalign calibrate.")
        ] = None,
        pixel_mm: Annotated[
            float | None,
            typer.Option(
                "--pixel-mm", help="--axis both or --region shaft on a rig: pixel size (mm)."
            ),
        ] = None,
        region: RegionOption = None,
        echo: EchoOption = None,
        record: Annotated[
            Path | None, typer.Option("--record", help="Write the session (HDF5).")
        ] = None,
        offset_mm: Annotated[
            float, typer.Option("--offset-mm", help="Sim: initial offset (mm).")
        ] = 0.0,
        rotation_deg: Annotated[
            float, typer.Option("--rotation-deg", help="Sim: initial rotation (deg).")
        ] = 0.0,
        seed: Annotated[int, typer.Option("--seed", help="Sim: tissue / noise seed.")] = 0,
        preset: Annotated[
            str, typer.Option("--preset", help="Sim preset: default, realistic or small.")
        ] = "default",
        calibrate_first: Annotated[
            bool,
            typer.Option(
                "--calibrate/--no-calibrate",
                help="Sim without --config: calibrate at the needle plane before misaligning.",
            ),
        ] = True,
        strategy: Annotated[
            str | None, typer.Option("--strategy", help="flank (default), model, paper or refine.")
        ] = None,
        metric: Annotated[
            str | None,
            typer.Option(
                "--metric",
                help="Energy of each window: paper (default), tracked (the motor's own "
                "frequency), lockin (the motor's phase from the vibrator's readback) or "
                "tapered (the band energy of the Hann-tapered window).",
            ),
        ] = None,
        motion: MotionOption = None,
        normalise: NormaliseOption = False,
        robot_host: Annotated[str | None, typer.Option("--robot-host", help="UR: address.")] = None,
        capture: Annotated[
            str | None,
            typer.Option("--capture", help="UR: frame grabber, or igtl://HOST:PORT\\[/DEVICE]."),
        ] = None,
        vibrator: Annotated[
            str | None,
            typer.Option("--vibrator", help="UR: tcp://host:port or a VESC serial port."),
        ] = None,
        igtl_out: Annotated[
            str | None,
            typer.Option(
                "--igtl-out",
                help="Serve heatmap, E_avg, state and probe pose over OpenIGTLink on "
                "HOST:PORT (loopback when only PORT is given), e.g. for 3D Slicer.",
            ),
        ] = None,
        dry_run: Annotated[
            bool,
            typer.Option(
                "--dry-run", help="UR: read the arm and print every planned moveL; never move."
            ),
        ] = False,
        json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    ) -> None:
        """Restore the needle plane along one axis using only the vibration energy."""
        from ..control import RestoreConfig
        from ..control._report import run_restoration
        from ..hardware._worlds import open_world

        cfg = RestoreConfig.from_toml(config) if config else RestoreConfig(axis=axis)
        if config and cfg.axis.value != axis:
            cfg = cfg.replace(axis=axis)
        if strategy:
            cfg = cfg.replace(strategy=strategy)
        if metric:
            cfg = cfg.replace(metric=metric)
        if motion or normalise:
            cfg = cfg.replace(motion=motion, normalise_amplitude=normalise)
        if pixel_mm is not None:
            cfg = cfg.replace(pixel_mm=pixel_mm)
        if region:
            cfg = cfg.replace(region=region)
        if echo is not None:
            cfg = cfg.replace(echo_refine=echo)
        if world != "sim" and (offset_mm or rotation_deg):
            raise fail("--offset-mm / --rotation-deg only apply to --world sim")
        if dry_run and world != "ur":
            raise fail("--dry-run applies to --world ur (the simulator never moves a real arm)")
        sinks = [_record_sink(record)] if record else []
        with contextlib.ExitStack() as stack:
            publisher = None
            if igtl_out:
                from ..hardware.igtl import IgtlPublisher, parse_host_port

                publisher = stack.enter_context(IgtlPublisher(*parse_host_port(igtl_out)))
                if not json_out:
                    where = "{}:{}".format(*publisher.address)
                    print(f"vibalign: serving OpenIGTLink on {where}", file=sys.stderr)
            w = stack.enter_context(
                open_world(
                    world,
                    seed=seed,
                    preset=preset,
                    robot_host=robot_host,
                    capture=capture,
                    vibrator=vibrator,
                    dry_run=dry_run,
                )
            )
            if publisher is not None:
                spacing = None
                if w.sim is not None:  # (row, column) mm of the simulated B-mode
                    dz, dx = w.sim.imaging.pixel_mm
                    spacing = (dx, dz)
                sinks.append(publisher.sink(source=w.source, spacing_mm=spacing))
            progress = _Progress(f"restore {cfg.axis.value}", quiet=json_out)
            try:
                res = run_restoration(
                    w,
                    cfg,
                    offset_mm=offset_mm,
                    rotation_deg=rotation_deg,
                    calibrate_first=w.sim is not None and config is None and calibrate_first,
                    sinks=sinks,
                    progress=progress,
                    meta={"world": world, "seed": seed},
                )
            finally:
                progress.close()
        session, before, after = res.session, res.truth_before, res.truth_after
        out = {
            "status": session.status,
            "message": session.message,
            "axis": cfg.axis.value,
            "positions": len(session),
            "frames": session.frames_used,
            "final_position": float(session.positions[-1]) if len(session) else 0.0,
            "wall_s": round(res.wall_s, 3),
        }
        if before is not None and after is not None:
            out["truth_before"] = before
            out["truth_after"] = after
        if record:
            out["record"] = str(record)
        if session.meta.get("echo"):
            out["echo"] = session.meta["echo"]
            warn(session.meta["echo"])
        if json_out:
            echo_json(out)
        else:
            print(f"{session.status}: {session.message}")
            if before is not None:
                for one in cfg.axis.single:
                    key = one.truth_key
                    print(f"true misalignment: {before[key]:+.3f} -> {after[key]:+.3f} {one.unit}")
        ended = ("converged", "budget") if cfg.axis.value == "both" else ("converged",)
        if session.status not in ended:
            raise typer.Exit(1)

    @app.command("calibrate")
    @user_errors
    def calibrate_cmd(
        output: Annotated[Path, typer.Option("--output", "-o", help="TOML file.")] = Path(
            "vibalign.toml"
        ),
        world: Annotated[str, typer.Option("--world", help="sim, ur or ros.")] = "sim",
        axis: Annotated[
            str,
            typer.Option(
                "--axis",
                help="translation (mm), rotation (deg) or both (the translation sweep, into an "
                "axis-both config).",
            ),
        ] = "translation",
        seed: Annotated[int, typer.Option("--seed", help="Sim: tissue / noise seed.")] = 0,
        preset: Annotated[
            str, typer.Option("--preset", help="Sim preset: default, realistic or small.")
        ] = "default",
        offsets: Annotated[
            str | None, typer.Option("--offsets", help="Comma-separated sweep offsets (mm or deg).")
        ] = None,
        repeats: Annotated[int, typer.Option("--repeats", help="Windows at the start pose.")] = 6,
        metric: Annotated[
            str,
            typer.Option(
                "--metric",
                help="Energy of each window: paper, tracked (the motor's own "
                "frequency), lockin (the motor's phase from the vibrator's readback) or "
                "tapered (the band energy of the Hann-tapered window).",
            ),
        ] = "paper",
        motion: MotionOption = None,
        normalise: NormaliseOption = False,
        region: RegionOption = None,
        pixel_mm: Annotated[
            float | None,
            typer.Option("--pixel-mm", help="--region shaft on a rig: pixel size (mm)."),
        ] = None,
        robot_host: Annotated[str | None, typer.Option("--robot-host", help="UR: address.")] = None,
        capture: Annotated[str | None, typer.Option("--capture", help="UR: frame grabber.")] = None,
        vibrator: Annotated[str | None, typer.Option("--vibrator", help="UR: vibrator.")] = None,
        follow_drift: Annotated[
            bool,
            typer.Option(
                "--follow-drift",
                help="Write the drift the sweeps measure into the configuration "
                "(drift_mm_per_s): the controller then follows the drifting plane.",
            ),
        ] = False,
        json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    ) -> None:
        """Sweep offsets around the current pose, fit the attenuation curve, write TOML."""
        from .._errors import InputError
        from ..control import RestoreConfig, calibrate
        from ..hardware._worlds import open_world

        offs = None
        if offsets:
            try:
                offs = [float(v) for v in offsets.split(",") if v.strip()]
            except ValueError:
                raise InputError(
                    f"--offsets: expected numbers like -2,-1,0,1,2; got {offsets!r}"
                ) from None
        # the settings checked before any device opens
        base = RestoreConfig(
            axis=axis,
            metric=metric,
            motion=motion,
            normalise_amplitude=normalise,
            region=region,
            pixel_mm=pixel_mm,
        )
        w = open_world(
            world, seed=seed, preset=preset, robot_host=robot_host, capture=capture,
            vibrator=vibrator,
        )  # fmt: skip
        with w:
            if w.sim is not None and base.pixel_mm is None and base.needs_pixel_mm:
                base = base.replace(pixel_mm=float(w.sim.imaging.pixel_mm[1]))
            result = calibrate(
                w.robot,
                w.source,
                w.vibrator,
                axis=axis,
                offsets=offs,
                repeats=repeats,
                config=base,
                sleep=w.sleep,
                follow_drift=follow_drift,
            )
            if result.config.axis.value == "both" and w.sim is not None:
                pixel = float(w.sim.imaging.pixel_mm[1])  # the image's columns, mm
                result = dataclasses.replace(result, config=result.config.replace(pixel_mm=pixel))
        fit = result.fit
        result.config.to_toml(
            output,
            comment=(
                f"vibalign calibrate --world {world} --axis {axis}: attenuation fit "
                f"center {fit['center']:+.3f}, width {fit['width']:.3f}, "
                f"floor {fit['floor']:.4g}, amplitude {fit['amplitude']:.4g}"
            ),
        )
        summary = result.summary()
        summary["output"] = str(output)
        if json_out:
            echo_json(summary)
        else:
            c = result.config
            drift = ""
            if "drift" in fit:
                drift = (
                    f"; drift {fit['drift'] * 1000:+.2f} +- {fit['drift_sd'] * 1000:.2f} um/s, "
                    f"used {c.drift_mm_per_s * 1000:+.2f}"
                )
            print(
                f"wrote {output}: kp={c.kp:.4g} {c.axis.unit}/unit, e_max={c.e_max:.4g}, "
                f"threshold={c.threshold:.3g} (fit width {fit['width']:.3g} {c.axis.unit}"
                f"{drift})"
            )

    @app.command("demo")
    @user_errors
    def demo_cmd(
        out_dir: Annotated[Path, typer.Option("--out-dir", help="Report folder.")] = Path(
            "vibalign-demo"
        ),
        quick: Annotated[
            bool, typer.Option("--quick", help="Small images, no video (tests).")
        ] = False,
        seed: Annotated[int, typer.Option("--seed", help="Simulator seed.")] = 0,
        json_out: Annotated[
            bool, typer.Option("--json", help="Print the summary as JSON.")
        ] = False,
        preset: Annotated[
            str | None,
            typer.Option("--preset", help="Simulator preset (default, realistic; --quick: small)."),
        ] = None,
    ) -> None:
        """Misalign the simulated probe by 3 mm, restore; then 12.5°, restore; report."""
        from ..control._report import run_demo

        displays: list[_Progress] = []

        def factory(name: str):
            for d in displays:
                d.close()
            d = _Progress(f"demo: {name}", quiet=json_out)
            displays.append(d)
            return d

        t0 = time.perf_counter()
        try:
            summary = run_demo(
                out_dir, quick=quick, seed=seed, progress_factory=factory, preset=preset
            )
        finally:
            for d in displays:
                d.close()
        summary["wall_s"] = round(time.perf_counter() - t0, 2)
        if json_out:
            echo_json(summary)
            return
        for c in summary["cases"]:
            u = c["unit"]
            if "final_error_deg" in c:  # the combined case
                print(
                    f"{c['axis']:<11} initial error {c['initial_error']:+6.2f} mm, "
                    f"{c['initial_error_deg']:+.2f} deg  ->  final {c['final_error']:+.3f} mm, "
                    f"{c['final_error_deg']:+.3f} deg   ({c['positions']} positions, needle CNR "
                    f"{c['cnr_before']:.1f} -> {c['cnr_after']:.1f}, {c['status']})"
                )
                continue
            print(
                f"{c['axis']:<11} initial error {c['initial_error']:+6.2f} {u}  ->  final "
                f"{c['final_error']:+.3f} {u}   ({c['positions']} positions, needle CNR "
                f"{c['cnr_before']:.1f} -> {c['cnr_after']:.1f}, {c['status']})"
            )
            for note in c["notes"]:
                warn(note)
        print(f"report: {Path(out_dir) / 'report.md'}  ({summary['wall_s']:.0f} s)")

    bench = typer.Typer(help="Benchmarks in simulation.", no_args_is_help=True)
    app.add_typer(bench, name="benchmark")

    @bench.command("paper")
    @user_errors
    def bench_paper(
        trials: Annotated[int, typer.Option("--trials", help="Trials per offset and sign.")] = 10,
        workers: Annotated[int, typer.Option("--workers", help="Parallel processes.")] = 2,
        strategy: Annotated[
            str, typer.Option("--strategy", help="flank, model, paper or refine.")
        ] = "flank",
        preset: Annotated[
            str, typer.Option("--preset", help="Simulator preset: default or realistic.")
        ] = "default",
        seed: Annotated[
            int,
            typer.Option("--seed", help="Base seed of the trial draw (tissues, angles, depths)."),
        ] = 0,
        out: Annotated[Path, typer.Option("--out", help="Result JSON.")] = Path(
            "benchmarks/results/paper.json"
        ),
        json_out: Annotated[bool, typer.Option("--json", help="Print the summary JSON.")] = False,
        axis: Annotated[
            list[str] | None, typer.Option("--axis", help="Only this axis (repeatable).")
        ] = None,
        geometry: Annotated[
            str,
            typer.Option(
                "--geometry",
                help="Needle placement: inplane (skin entry beside the probe's end) or "
                "centred (imaged shaft centred under the probe; hardest for rotation).",
            ),
        ] = "inplane",
        scheduler: Annotated[
            str | None,
            typer.Option(
                "--scheduler",
                help="Run the trials on Dask: 'local' (a LocalCluster of --workers processes) "
                "or tcp://HOST:PORT (a running dask scheduler). Needs vibalign[dask].",
            ),
        ] = None,
        metric: BenchMetricOption = "paper",
        region: RegionOption = None,
        echo: EchoOption = None,
        sim_kernels: SimKernelsOption = None,
        sim_device: SimDeviceOption = None,
    ) -> None:
        """The paper's protocol (1-3 mm, 2.5-12.5°, both signs) in simulation."""
        from ..control._benchmark import format_table, run_paper_benchmark

        use_sim_kernels(sim_kernels, device=sim_device)

        result = run_paper_benchmark(
            trials=trials,
            workers=workers,
            strategy=strategy,
            preset=preset,
            seed=seed,
            out=out,
            log=progress_log(json_out),
            axes=tuple(axis) if axis else ("translation", "rotation"),
            geometry=geometry,
            scheduler=scheduler,
            metric=metric,
            region=region,
            echo=echo,
        )
        if json_out:
            echo_json(result["summary"])
        else:
            print(format_table(result))
            print(f"results: {out}")

    @bench.command("combined")
    @user_errors
    def bench_combined(
        trials: Annotated[int, typer.Option("--trials", help="Drawn trials.")] = 10,
        workers: Annotated[int, typer.Option("--workers", help="Parallel processes.")] = 1,
        preset: Annotated[
            str, typer.Option("--preset", help="Simulator preset: default or realistic.")
        ] = "default",
        seed: Annotated[int, typer.Option("--seed", help="Seed of the trial draw.")] = 0,
        baselines: Annotated[
            bool,
            typer.Option(
                "--baselines/--no-baselines",
                help="Also run sequential translation-then-rotation and alternating "
                "coordinate search on the same trials.",
            ),
        ] = True,
        out: Annotated[Path, typer.Option("--out", help="Result JSON.")] = Path(
            "benchmarks/results/combined.json"
        ),
        json_out: Annotated[bool, typer.Option("--json", help="Print the summary JSON.")] = False,
        scheduler: Annotated[
            str | None,
            typer.Option("--scheduler", help="Dask: 'local' or tcp://HOST:PORT (vibalign[dask])."),
        ] = None,
        metric: BenchMetricOption = "paper",
        region: RegionOption = None,
        echo: EchoOption = None,
        sim_kernels: SimKernelsOption = None,
        sim_device: SimDeviceOption = None,
    ) -> None:
        """Unknown combined offsets (|d| <= 3 mm, |theta| <= 12.5 deg) in simulation."""
        from ..control._benchmark import run_combined_benchmark

        use_sim_kernels(sim_kernels, device=sim_device)

        result = run_combined_benchmark(
            trials=trials,
            workers=workers,
            preset=preset,
            seed=seed,
            baselines=baselines,
            out=out,
            log=progress_log(json_out),
            scheduler=scheduler,
            metric=metric,
            region=region,
            echo=echo,
        )
        keys = ("translation", "rotation", "positions_mean", "trials", "baselines")
        summary = {k: result[k] for k in keys}
        if json_out:
            echo_json(summary)
            return
        where = f", region {region}" if region else ""
        print(
            f"combined restoration (SIMULATION, preset {preset}, seed {seed}, "
            f"metric {metric}{where})"
        )
        rows = [("axis both", summary), *result["baselines"].items()]
        print(f"{'method':<12} {'mm mean/std/worst':>22} {'deg mean/std/worst':>22} positions")
        for name, s in rows:
            t, r = s["translation"], s["rotation"]
            print(
                f"{name:<12} {t['mean_mm']:6.3f} {t['std_mm']:6.3f} {t['worst_mm']:6.3f}   "
                f"{r['mean_deg']:6.3f} {r['std_deg']:6.3f} {r['worst_deg']:6.3f}   "
                f"{s['positions_mean']:.1f}"
            )
        print(f"results: {out}")
