"""One-off interoperability check: Python zarr 2.x opens stores written by this crate.

Write copies with the Rust writer first, e.g.
    cargo run --release -p diffpolicy-replay-buffer --example copy_episodes \
        ../shared/data/pusht_expert_v0.zarr /tmp/copy_all.zarr 200 17913
    cargo run --release -p diffpolicy-replay-buffer --example copy_episodes \
        ../shared/data/pusht_expert_v0.zarr /tmp/copy10.zarr 10
then run (needs zarr 2.x + numcodecs, e.g. ~/.cache/diffpolicy/venv-torch-2.15.0/bin/python):
    python crates/replay-buffer/scripts/check_with_python_zarr.py REF /tmp/copy_all.zarr:200 /tmp/copy10.zarr:10
"""
import sys

import numpy as np
import zarr


def main():
    ref = zarr.open(sys.argv[1], 'r')
    for arg in sys.argv[2:]:
        path, n_eps = arg.rsplit(':', 1)
        n_eps = int(n_eps)
        z = zarr.open(path, 'r')
        ends = z['meta/episode_ends'][:]
        n = int(ends[-1])
        assert len(ends) == n_eps and np.array_equal(ends, ref['meta/episode_ends'][:n_eps]), ends
        print(path, 'episode_ends ok', ends.dtype, len(ends), n, z['meta/episode_ends'].compressor)
        for k in ref['data']:
            a, b = z['data'][k], ref['data'][k]
            assert a.dtype == b.dtype and a.shape[1:] == b.shape[1:] and a.shape[0] == n, (k, a.shape, a.dtype)
            assert np.array_equal(a[:], b[:n]), k
            print(' ', k, a.shape, a.dtype, a.chunks, a.compressor, 'equal to reference rows')
    print('OK')


if __name__ == '__main__':
    main()
