"""Demonstrations on disk (paper §4.2), sequences (§3.2), rare-event undersampling (§3.3).

Depends on ``semi_torchrl.envs`` (collection drives the env) and TorchRL's replay buffers.
"""

from semi_torchrl.data.sequences import (
    SequenceSampler,
    frames_view,
    gather_sequences,
    sequence_indices,
)
from semi_torchrl.data.storage import (
    FORMAT,
    FORMAT_VERSION,
    FRAME_KEYS,
    METADATA_FILE,
    STORAGE_DIR,
    DatasetInfo,
    code_fingerprint,
    collect,
    contact_sheet,
    episode_seed,
    format_summary,
    load_dataset,
    make_collect_env,
    make_collect_policy,
    read_metadata,
    summarize,
)
from semi_torchrl.data.undersampling import (
    BRAKE_THRESHOLD,
    STEER_THRESHOLD,
    IndexSampler,
    achieved_ratio,
    rare_mask,
    undersample_indices,
)

__all__ = [
    "BRAKE_THRESHOLD", "FORMAT", "FORMAT_VERSION", "FRAME_KEYS", "METADATA_FILE", "STORAGE_DIR", "STEER_THRESHOLD",
    "DatasetInfo", "IndexSampler", "SequenceSampler", "achieved_ratio", "code_fingerprint", "collect",
    "contact_sheet", "episode_seed", "format_summary", "frames_view", "gather_sequences",
    "load_dataset", "make_collect_env", "make_collect_policy", "rare_mask", "read_metadata",
    "sequence_indices", "summarize", "undersample_indices",
]
