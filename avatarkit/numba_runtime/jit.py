"""numba settings every avatarkit kernel compiles with, and the work-item counter they share.

Importing this module points numba's JIT cache at the user cache (``$AVATARKIT_CACHE/numba``)
before numba reads its configuration, so compiled kernels outlive fresh clones and wheel
installs.
"""

from __future__ import annotations

import os

from avatarkit.paths import cache_dir

# The JIT cache must outlive fresh clones and wheel installs, so it goes to the user
# cache unless the user chose a folder; set before numba reads its configuration.
if not os.environ.get("NUMBA_CACHE_DIR"):
    os.environ["NUMBA_CACHE_DIR"] = str(cache_dir("numba"))

import numba  # noqa: E402
import numpy as np  # noqa: E402
from numba import types  # noqa: E402
from numba.extending import intrinsic  # noqa: E402

if not numba.config.CACHE_DIR:  # numba was imported by someone else before the line above
    numba.config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]

# No nnan/ninf: the compositing rules compare against thresholds and must see NaN as NaN.
FASTMATH = {"contract", "nsz", "arcp", "reassoc"}
JIT = dict(cache=True, error_model="numpy", fastmath=FASTMATH, nogil=True)


@intrinsic
def _fetch_add(typingctx, counter, value):
    """Atomically adds ``value`` to ``counter[0]`` (int64) and returns the old value."""
    if not (isinstance(counter, types.Array) and counter.dtype == types.int64 and value == types.int64):
        return None

    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        return builder.atomic_rmw("add", ary.data, args[1], "monotonic")

    return types.int64(counter, types.int64), codegen


@numba.njit(inline="always", **JIT)
def next_item(counter, n_items):
    """Claims the next of ``n_items`` work items from a counter shared by all workers; -1 when done.

    Workers that each pull the next item (heaviest first) finish together however the
    operating system schedules them: a static split waits for the slowest worker.
    """
    i = _fetch_add(counter, np.int64(1))
    return i if i < n_items else -1
