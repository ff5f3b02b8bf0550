"""Safe eager reading of .npz data files (motion, capture, pose spaces, exemplar
databases): never unpickles, names the file and key in every error."""

from __future__ import annotations

import numpy as np

__all__ = ["read_npz"]


def read_npz(src: str) -> dict[str, np.ndarray]:
    """All arrays of an .npz file, loaded eagerly, never unpickling (allow_pickle=False:
    a data file must not execute code). ValueError naming the file (and key) for a file
    that is not an .npz, a single .npy, object arrays or a corrupt member."""
    try:
        z = np.load(src, allow_pickle=False)
    except FileNotFoundError:
        raise FileNotFoundError(f"{src}: file not found") from None
    except Exception:  # whatever a damaged header raises (OSError, BadZipFile, ...)
        raise ValueError(f"{src}: not a valid .npz file") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise ValueError(f"{src}: not a valid .npz file (found a single .npy array)")
    out: dict[str, np.ndarray] = {}
    with z:
        for k in z.files:
            try:
                out[k] = z[k]
            except ValueError as e:
                if "pickle" in str(e).lower():
                    raise ValueError(f"{src}: {k}: object arrays are not allowed") from None
                raise ValueError(f"{src}: {k}: cannot read array (corrupt file?)") from None
            except Exception:
                # a damaged member: bad CRC or magic number, truncated or invalid deflate
                # data, a broken .npy header (OverflowError, MemoryError for a huge shape, ...)
                raise ValueError(f"{src}: {k}: cannot read array (corrupt file?)") from None
    return out
