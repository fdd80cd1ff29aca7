"""The client's timeout is a public typed error, ServiceTimeout (a ServiceError), whose
one-line message says what timed out and after how many seconds (it was a private
_TimedOut saying "within the timeout")."""

from __future__ import annotations

import socket
import threading

import numpy as np
import pytest

from omniunet_edge.errors import OmniUnetError, ServiceError
from omniunet_edge.serve import client
from omniunet_edge.serve.client import ServiceTimeout


class _Mute:
    """A Unix socket that accepts connections and never answers; ``read`` False: never reads
    either, so a large request fills the socket buffer and the send blocks."""

    def __init__(self, path, read: bool) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.bind(str(path))
        self.sock.listen(4)
        self.read, self.conns, self.stop = read, [], threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        self.sock.settimeout(0.05)
        while not self.stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except (TimeoutError, OSError):
                for c in self.conns:
                    if self.read:
                        c.setblocking(False)
                        try:
                            c.recv(1 << 20)
                        except OSError:
                            pass
                continue
            self.conns.append(conn)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(60)
        for c in self.conns:
            c.close()
        self.sock.close()


@pytest.mark.parametrize("read,what", [(True, "waiting for the reply of"), (False, "sending the request to")])
def test_a_timeout_says_what_timed_out_and_after_how_long(tmp_path, read, what):
    path = tmp_path / "mute.sock"
    mute = _Mute(path, read)
    rgb = np.zeros((8, 8, 3), np.uint8) if read else np.zeros((1200, 1600, 3), np.uint8)  # 5.8 MB: the send blocks
    try:
        with pytest.raises(ServiceTimeout) as info:
            client.request(path, rgb, timeout=0.75, max_request=64 * 2**20)
    finally:
        mute.close()
    exc = info.value
    assert isinstance(exc, ServiceError) and isinstance(exc, OmniUnetError)
    assert str(exc) == f"{what} omniunet-serve at {path} timed out after 0.75 s (the call's timeout)"
    assert "\n" not in str(exc)
    assert (exc.what, exc.timeout_s, exc.socket_path) == (what, 0.75, str(path))


def test_it_is_exported_with_the_clients_other_errors():
    assert {"ServiceTimeout", "ServiceError", "InputError", "request"} <= set(client.__all__)
    assert client.ServiceTimeout.__module__ == "omniunet_edge.serve.client"
    assert not hasattr(client, "_TimedOut")
    assert issubclass(client.ServiceTimeout, client.ServiceError)
