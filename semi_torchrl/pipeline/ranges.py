"""The allowed range of every numeric key of the recipes' schemas (``pipeline/config.py``).

Why here, as one table: ``compose_config`` checks a composed config against ``RANGES``
(``utils/ranges.check_ranges``) before anything runs, so ``eval.num_routes=-1`` is one line
at once instead of a crash in the evaluation stage after all the training. An entry is a field
name, or a dotted suffix where one name means two things (``dagger.rounds`` is not a count of
steps); the longest matching suffix wins. A list's or dict's entries each get the range.
``tests/test_user_errors.py`` asserts that every numeric field of every schema has an entry.
Intervals: ``[a, b]`` closed, ``(a, b)`` open, ``inf`` unbounded; None (an optional key left
off) is always allowed.
"""

from __future__ import annotations

__all__ = ["RANGES"]

COUNT = "[1, inf)"  # at least one: steps, frames, routes, workers, widths, batch sizes
NON_NEGATIVE = "[0, inf)"
POSITIVE = "(0, inf)"
PROBABILITY = "[0, 1]"
FRACTION = "[0, 1)"

RANGES: dict[str, str] = {
    # counts
    **dict.fromkeys(("steps", "frames", "num_routes", "num_workers", "threads", "batch", "batch_size",
                     "ckpt_every", "log_every", "val_every", "val_size", "n_s", "num_masks", "episode_len",
                     "max_steps", "video_max_steps", "select_routes", "route_batch", "pedal_horizon",
                     "bev_size", "scale", "every", "n", "dead_code_steps", "num_codes", "embedding_dim",
                     "hidden_channels", "in_channels", "channels", "compressor", "head_hidden", "conv",
                     "dry_run_workers"), COUNT),
    # counts that may be zero: 0 turns the thing off
    **dict.fromkeys(("dagger.rounds", "rounds", "contact_sheet", "max_retries", "num_res_blocks",
                     "num_downsamples"), NON_NEGATIVE),
    # seeds: numpy and the route seeds take non-negative integers only
    **dict.fromkeys(("seed", "seeds", "select_seed", "select_seeds"), NON_NEGATIVE),
    "first_route": NON_NEGATIVE,  # an evaluation route index: 0 is the first
    # probabilities and fractions
    **dict.fromkeys(("mask_prob", "probe_mask_prob", "perturb.prob", "prob", "brake_threshold",
                     "steer_threshold", "perturb.throttle", "perturb.steer", "perturb.brake"), PROBABILITY),
    **dict.fromkeys(("val_fraction", "ema_decay"), FRACTION),
    # rates, weights and scales
    **dict.fromkeys(("lr", "brake_abundant_per_rare", "speed_scale", "num_cpus_per_worker", "start_timeout_s",
                     "route_m", "max_class_weight", "class_weight_scale", "num_cpus_per_task", "poll_s"), POSITIVE),
    "num_gpus_per_task": NON_NEGATIVE,  # table2's ray section: 0 asks for no GPU
    "num_gpus_per_worker": NON_NEGATIVE,  # an evaluation task's GPUs on Ray (device=cuda)
    **dict.fromkeys(("abundant_per_rare", "aux_weight", "weight_decay", "beta", "oversample", "noise",
                     "density", "class_weight_power"), NON_NEGATIVE),
}
