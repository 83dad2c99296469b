"""``surfcli optimize``: closed-loop optimisation of the RGB-D sweep (RUS §III-G, Eq. 6, CEM)."""

from __future__ import annotations

import click

from surfcli.cli.options import field_option, json_option, print_result
from surfcli.robot.models import ROBOTS
from surfcli.rus.cem import CEMConfig
from surfcli.rus.gain import GainConfig
from surfcli.rus.optimize import OPTIMIZERS, OptimizeConfig as O
from surfcli.rus.optimizer_bo import BOConfig
from surfcli.rus.sweep_extent import EXTENTS, RegionConfig
from surfcli.rus.twin import SOURCES, TwinConfig
from surfcli.stages.optimize import RIGS, Config


@click.command("optimize")
@click.argument("run_dir", type=click.Path(file_okay=False))
@field_option(Config, "rig", "--rig", type=click.Choice(RIGS),
              help="sim: ray-cast the sensor over --scene; replay: serve each pose from the "
                   "nearest frame of --from; hardware: move the UR arm and record with the "
                   "camera of --rig-file (a dry run without --execute; docs/hardware.md).")
@field_option(Config, "scene", "--scene", type=click.Path(file_okay=False))
@field_option(Config, "replay_from", "--from", type=click.Path(file_okay=False))
@field_option(O, "optimizer", "--optimizer", type=click.Choice(OPTIMIZERS),
              help="cem: the paper's (70 sweeps); bo: Bayesian optimisation (20); constant: "
                   "constant heights on a grid; replay: 10 sweeps, candidates evaluated on "
                   "replayed frames of earlier sweeps; twin: 10 sweeps, a model of the "
                   "subject searched in simulation, its best candidates confirmed "
                   "(docs/optimize.md).")
@field_option(O, "robot", "--robot", type=click.Choice([*ROBOTS, "free"], case_sensitive=False))
@field_option(Config, "rig_file", "--rig-file", type=click.Path(dir_okay=False))
@field_option(O, "seed", "--seed", type=int)
@field_option(CEMConfig, "n_epochs", "--epochs", type=int, help="CEM N_epochs (§III-G).")
@field_option(CEMConfig, "n_agents", "--agents", type=int, help="CEM N_agents.")
@field_option(CEMConfig, "n_best", "--best", type=int, help="CEM N_best.")
@field_option(BOConfig, "budget", "--budget", type=int, help="bo: sweeps in total.")
@click.option("--twin-budget", "twin_budget", type=int, default=TwinConfig.budget,
              show_default=True,
              help="twin: robot sweeps in total (at most 10; the model's sweep included).")
@click.option("--twin-source", "twin_source", type=click.Choice(SOURCES),
              default=TwinConfig.source, show_default=True,
              help="twin: build the model from the first real sweep (sweep) or from the "
                   "top-view capture's localize subject (top).")
@click.option("--twin-agents", "twin_agents", type=int, default=TwinConfig.agents,
              show_default=True, help="twin: candidates per epoch of the search on the model.")
@click.option("--twin-epochs", "twin_epochs", type=int, default=TwinConfig.epochs,
              show_default=True, help="twin: epochs of the search on the model.")
@field_option(O, "height_range_m", "--height-range", metavar="LO,HI",
              help="Camera height above the subject's top, m (default: sensor min range to "
                   "+0.18 m, within the arm's reach; the paper: 0.17,0.35).")
@field_option(O, "constant_heights_m", "--heights", metavar="H1,H2,...",
              help="constant: the heights to sweep, m (default every 1 cm over the range).")
@field_option(O, "step_m", "--step", type=float)
@field_option(O, "workers", "--workers", type=int,
              help="Parallel processes for the agents (1 on the hardware rig: one arm).")
@field_option(GainConfig, "resweeps", "--resweeps", type=int,
              help="Fresh-noise sweeps of the chosen trajectory and of the best constant "
                   "height each, for the gain and its 95 % interval (0: skip; sim rig).")
@field_option(GainConfig, "grid", "--gain-grid", type=int,
              help="Extra constant heights over the range swept once each as candidates "
                   "for the best constant (besides the chosen trajectory's mean height).")
@field_option(Config, "execute", "--execute", is_flag=True)
@field_option(Config, "extent", "--extent", type=click.Choice(EXTENTS))
@field_option(RegionConfig, "side", "--side", type=click.Choice(["left", "right"]))
@json_option
def optimize(run_dir, rig, scene, replay_from, optimizer, robot, rig_file, seed, n_epochs,
             n_agents, n_best, budget, twin_budget, twin_source, twin_agents, twin_epochs,
             height_range_m, constant_heights_m, step_m, workers,
             resweeps, grid, execute, extent, side, as_json) -> None:
    """Optimise the sweep's height profile (Eq. 6) by scan → composite → cluster → score.

    Reads RUN_DIR/localize/localize.json (run 'surfcli localize' first). Writes
    RUN_DIR/optimize/: history.csv (one row per agent), best.json (surfcli/trajectory@1:
    the best trajectory, poses in the robot base and scene frames; `surfcli capture
    --trajectory` records it), optimize.json (summary, with the gain over the best constant
    height and its 95 % interval from fresh-noise re-sweeps, and CEM's last-vs-first round
    check), recommended.json (best.json's trajectory, or the constant sweep that is as good
    within the noise), optimize.png (score per epoch, Fig. 9a) and reconstructions.png
    (Fig. 10).

    \b
    Examples:
      surfcli optimize runs/a --scene scenes/leg
      surfcli optimize runs/a --scene scenes/leg --optimizer bo --json | jq .best.score
      surfcli optimize runs/a --scene scenes/leg --optimizer twin --json | jq .twin.search
      surfcli optimize runs/a --scene scenes/leg --resweeps 8 --json | jq .gain_over_constant
      surfcli optimize runs/a --scene scenes/cyl --optimizer constant --robot free
      surfcli optimize runs/a --scene scenes/adult --extent region --side left
      surfcli optimize runs/b --rig hardware --rig-file rig.json     # dry run, sends nothing
      surfcli optimize runs/b --rig hardware --rig-file rig.json --execute

    On the hardware rig the agents run one after another on the one arm; every sweep is
    checked against the rig file's envelope before it starts (a refused sweep is skipped,
    status 'refused'; a round with every sweep refused is exit 3) and its frames are kept
    in RUN_DIR/captures/optimize_r<round>_a<agent>/.
    """
    from surfcli.runs.rundir import RunDir
    from surfcli.stages import optimize as stage

    # BO's batch follows --workers, also on hardware (the same draws as in simulation)
    opt = O(optimizer=optimizer, seed=seed, robot=robot, workers=workers, step_m=step_m,
            cem=CEMConfig(n_agents=n_agents, n_best=n_best, n_epochs=n_epochs),
            bo=BOConfig(budget=budget, batch=max(1, workers)),
            twin=TwinConfig(budget=twin_budget, source=twin_source, agents=twin_agents,
                            epochs=twin_epochs),
            gain=GainConfig(resweeps=resweeps, grid=grid),
            constant_heights_m=_floats(constant_heights_m, "--heights"),
            height_range_m=_floats(height_range_m, "--height-range", 2))
    result = stage.run(RunDir(run_dir), Config(rig=rig, scene=scene, replay_from=replay_from,
                                               rig_file=rig_file, execute=execute,
                                               optimize=opt, extent=extent,
                                               region=RegionConfig(side=side)))
    print_result(result, as_json)


def _floats(text: str | None, what: str, n: int | None = None) -> tuple[float, ...] | None:
    """Comma-separated numbers (``n`` of them, if given), or None for no text."""
    from surfcli.errors import InputError

    if text is None:
        return None
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"{what} must be comma-separated numbers, got {text!r}") from None
    if n is not None and len(vals) != n:
        raise InputError(f"{what} takes LO,HI")
    return vals
