"""``covg_jax.export``: the deployment API in one place (kept for its users; the code lives in the
layers, docs/architecture.md):

* the bundle format and the default-parameter lookup: :mod:`covg_jax.bundle`;
* ``OnlineController`` and the lidar conversions: :mod:`covg_jax.deploy.online`;
* ``export_checkpoint`` (``covg export``): :mod:`covg_jax.learn.export`.
"""

from covg_jax.bundle import (  # noqa: F401
    CHECKPOINTS_DIR, COVG_CONTROLLER_KEYS, FORMAT_VERSION, PARAM_NAMES, BundleError, _param_relevant, _templates, arrays_hash,
    compatible, config_hash, default_params, expected_shapes, deployed_step, load_bundle, load_function, manifest_config,
    param_arrays, params_from_arrays, read_manifest, serialize_step, write_bundle,
)
from covg_jax.deploy.online import OnlineController, ranges_from_points, scan_from_ranges  # noqa: F401
from covg_jax.learn.export import export_checkpoint  # noqa: F401
