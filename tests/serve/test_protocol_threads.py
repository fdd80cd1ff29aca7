"""The wire format decoded from several threads at once: numpy's .npy header parser runs
``ast.literal_eval``, whose recursion counter CPython 3.11 shares between threads (gh-106905:
a spurious SystemError refused a well-formed reply once in this suite under load). The
decoder parses one header at a time; here many threads decode with the GIL switching as
often as it can, and every reply must come back whole."""

from __future__ import annotations

import io
import sys
import threading

import numpy as np

from omniunet_edge.serve import protocol


def test_replies_decode_whole_from_many_threads():
    buf = io.BytesIO()
    labels = np.arange(72 * 104, dtype=np.uint8).reshape(72, 104) % 8
    conf = np.linspace(0, 1, 72 * 104, dtype=np.float32).reshape(72, 104)
    np.savez(buf, labels=labels, confidence=conf)
    data = buf.getvalue()
    errors, done = [], []

    def work() -> None:
        for _ in range(150):
            try:
                got = protocol.decode_npz(data, max_decoded=1 << 22)
                assert np.array_equal(got["labels"], labels) and np.array_equal(got["confidence"], conf)
                done.append(1)
            except Exception as exc:  # noqa: BLE001 - what a thread met is the finding
                errors.append(f"{type(exc).__name__}: {exc}")

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        threads = [threading.Thread(target=work) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(600)
    finally:
        sys.setswitchinterval(old)
    assert not errors, errors[:3]
    assert len(done) == 8 * 150
