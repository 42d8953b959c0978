"""The driving section of the paper (section 4.4): pixel cost maps from top-down images.

Scenes and demonstrations come from a driving simulator (highway-env's intersection, rendered
headless), rewards from ERFNet-style image modules composed along the context hierarchy (traffic
rule, then manoeuvre) by :class:`chirl.ModularReward`, and planning from a batched soft value
iteration over one 64 x 64 grid per image (numba on CPU, torch on CUDA). docs/driving.md is the guide.

Examples
--------
>>> from chirl.roads import generate, train          # doctest: +SKIP
>>> ds = generate("roads", scenes=320, seed=0)        # doctest: +SKIP
>>> train(ds, "chirl", epochs=20, seed=0).metrics     # doctest: +SKIP
"""

from chirl.roads._bench import cost_figure, load_results, plan_roads, roads_cell, roads_table, run_roads_sweep
from chirl.roads._dataset import RoadsDataset, Scene, import_recordings
from chirl.roads._learn import RoadsResult, evaluate, fit, load_model, save_model, train
from chirl.roads._nets import DownsampleBlock, NonBottleneck1d, UpsampleBlock, build_reward, roads_hierarchy
from chirl.roads._scenes import generate
from chirl.roads._softvi import (
    GridSolution,
    maxent_gradient,
    occupancy,
    path_nll,
    sample_paths,
    soft_value_iteration,
)

__all__ = [
    "DownsampleBlock",
    "GridSolution",
    "NonBottleneck1d",
    "RoadsDataset",
    "RoadsResult",
    "Scene",
    "UpsampleBlock",
    "build_reward",
    "cost_figure",
    "evaluate",
    "fit",
    "generate",
    "import_recordings",
    "load_model",
    "load_results",
    "maxent_gradient",
    "occupancy",
    "path_nll",
    "plan_roads",
    "roads_cell",
    "roads_hierarchy",
    "roads_table",
    "run_roads_sweep",
    "sample_paths",
    "save_model",
    "soft_value_iteration",
    "train",
]
