"""Reading the released CNe TensorFlow checkpoint (``models/models-best``) into numpy arrays."""

from __future__ import annotations

import os

import numpy as np

__all__ = ["read_tf_checkpoint"]


def read_tf_checkpoint(prefix: str | os.PathLike) -> dict[str, np.ndarray]:
    """Return ``{variable name: array}`` of a TF checkpoint given its prefix (without ``.index``).

    Needs TensorFlow (``pip install .[tensorflow]``); feed the result to
    :meth:`matchers.nets.CNeNet.from_tf_variables`.
    """
    try:
        import tensorflow as tf
    except ImportError as exc:
        raise ImportError(
            "reading a CNe TensorFlow checkpoint needs TensorFlow: pip install .[tensorflow]"
        ) from exc
    reader = tf.train.load_checkpoint(str(prefix))
    return {name: np.asarray(reader.get_tensor(name)) for name in reader.get_variable_to_shape_map()}
