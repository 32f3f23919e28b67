"""Demonstrations on disk (paper §4.2), sequences (§3.2), rare-event undersampling (§3.3).

Depends on ``semi_torchrl.envs`` (collection drives the env) and TorchRL's replay buffers.
``storage`` is the on-disk format (read it with ``load_dataset``, write it with
``DatasetWriter``), ``collection`` fills it with the expert, ``inspection`` summarises it.
"""

from semi_torchrl.data.collection import (
    EPISODE_LEN,
    EpisodeScheduleEnv,
    collect,
    episode_seed,
    make_collect_env,
    make_collect_policy,
)
from semi_torchrl.data.dart import Perturbation
from semi_torchrl.data.inspection import (
    brake_light_frames,
    check_finite_columns,
    confounder_strength,
    contact_sheet,
    format_confounder,
    format_summary,
    nonfinite_frames,
    summarize,
)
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
    OPTIONAL_FRAME_KEYS,
    STORAGE_DIR,
    DamagedDatasetError,
    DatasetInfo,
    DatasetWriter,
    code_fingerprint,
    load_dataset,
    read_metadata,
    verify_dataset,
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
    "BRAKE_THRESHOLD", "EPISODE_LEN", "FORMAT", "FORMAT_VERSION", "FRAME_KEYS", "METADATA_FILE", "OPTIONAL_FRAME_KEYS", "STORAGE_DIR", "STEER_THRESHOLD",
    "DamagedDatasetError", "DatasetInfo", "DatasetWriter", "check_finite_columns", "nonfinite_frames", "verify_dataset", "EpisodeScheduleEnv", "IndexSampler", "SequenceSampler", "achieved_ratio",
    "code_fingerprint", "collect", "contact_sheet", "episode_seed", "format_summary", "frames_view",
    "Perturbation", "gather_sequences", "load_dataset", "make_collect_env", "make_collect_policy", "rare_mask", "read_metadata",
    "sequence_indices", "summarize", "undersample_indices",
    "brake_light_frames", "confounder_strength", "format_confounder",
]
