"""The marina as a registered dataset (:mod:`linesam.datasets.registry`): navigation logs with
the recorded sonar log, or without it a simulated one.

The source is the folder of the logs (default: the dataset cache, ``linesam data path stpere``,
under ``$LINESAM_DATA`` if set). With the recorded ``_IS.log`` there, its beams go through the
voting front-end with dead-reckoned motion correction (:func:`~.scenario.build_scenario`);
the truth is empty (no wall map of the real marina). Without it, the MSIS is simulated beam by
beam at the recorded beam times over the SYNTHETIC wall map, continuous 360 deg scan
(:class:`~.sector_sim.SectorScanSimulator`, noise from ``seed``); the truth is that wall map.
The metadata's ``navigation`` says whether the logs are recorded or a SYNTHETIC mission
(``linesam data synth``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from linesam.datasets.marina.logs import load_logs
from linesam.datasets.marina.scenario import MarinaConfig, build_scenario
from linesam.steps import Scenario


def default_folder() -> Path:
    """The dataset cache's marina folder (``linesam data path stpere``)."""
    from linesam.datasets.fetch import data_path

    return data_path("stpere")


def load(source: str | None = None, seed: int = 0, max_steps: int | None = None) -> Scenario:
    """The registry's loader: the marina from the logs in ``source`` (see the module
    docstring), its first ``max_steps`` steps if given (``None``: the whole mission)."""
    from linesam.datasets.marina.synthetic import mission_label

    logs = load_logs(Path(source) if source else default_folder())
    cfg = MarinaConfig() if max_steps is None else MarinaConfig(max_steps=max_steps)
    label = {"navigation": mission_label(logs.folder)}  # "recorded", or a SYNTHETIC mission
    if logs.is_path.exists():
        scen = build_scenario(logs, logs.is_path, cfg)[0]
        scen.metadata.update(label)
        return scen
    from linesam.datasets.marina.sector_sim import SectorScanSimulator
    from linesam.datasets.marina.sonar_sim import SonarSimConfig
    from linesam.datasets.marina.walls import load_walls

    sim = SectorScanSimulator(logs, load_walls(), cfg, SonarSimConfig(seed=seed), seed,
                              2 * np.pi, max_steps or 0)
    steps = [sim.step(None) for _ in range(len(sim))]
    return Scenario("marina", steps, sim.truth,
                    {**sim.metadata(), "initial_pose": np.asarray(sim.initial_pose, float),
                     **label})


__all__ = ["default_folder", "load"]
