"""Steps an episode against a running avavla policy server with the real `openpi-client`.

Run by tests/openpi_client.rs (`--port P`, with the interpreter named by the
AVAVLA_OPENPI_PYTHON environment variable); also usable by hand against `avavla serve`:
    python tests/openpi_client_check.py --port 8000
Sends LIBERO-style observations (uint8 224x224x3 images, which the server resizes, float64
state (8,), prompt str) and checks the reply's shapes and dtypes, the reset convention, a
fresh episode per connection, and that a bad observation raises the server's message.
"""

import argparse
import sys

import numpy as np
from openpi_client import websocket_client_policy


def observation(rng, prompt):
    return {
        "observation/image": rng.integers(0, 256, size=(224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, size=(224, 224, 3), dtype=np.uint8),
        "observation/state": rng.uniform(-1.0, 1.0, size=8).astype(np.float64),
        "prompt": prompt,
    }


def check_reply(out, chunk, dim):
    actions = out["actions"]
    assert isinstance(actions, np.ndarray), f"actions is a {type(actions)}, not an ndarray"
    assert actions.dtype == np.float32, actions.dtype
    assert actions.shape == (chunk, dim), actions.shape
    assert np.isfinite(actions).all(), actions
    assert out["policy_timing"]["infer_ms"] >= 0.0, out["policy_timing"]
    assert out["server_timing"]["infer_ms"] >= 0.0, out["server_timing"]
    return actions


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--steps", type=int, default=5)
    args = parser.parse_args()

    client = websocket_client_policy.WebsocketClientPolicy(host=args.host, port=args.port)
    meta = client.get_server_metadata()
    assert isinstance(meta, dict), meta
    chunk, dim = meta["action_chunk"], meta["action_dim"]
    assert meta["episode"]["reset_key"] == "reset", meta
    print(f"metadata: model={meta['model']} cameras={meta['cameras']} chunk={chunk} dim={dim}")

    rng = np.random.default_rng(0)
    seq = [observation(rng, "put the red block in the bowl") for _ in range(args.steps)]
    chunks = []
    for t, obs in enumerate(seq):
        out = client.infer(obs)
        chunks.append(check_reply(out, chunk, dim))
        if t > 0:
            assert "prev_total_ms" in out["server_timing"], out["server_timing"]
    # Recurrent: the first observation again continues the episode, so it differs ...
    cont = check_reply(client.infer(seq[0]), chunk, dim)
    assert not np.allclose(cont, chunks[0], atol=1e-4), "the recurrent state had no effect"
    # ... while "reset" (here a numpy bool scalar) starts a fresh episode.
    again = check_reply(client.infer(dict(seq[0], reset=np.bool_(True))), chunk, dim)
    assert np.allclose(again, chunks[0], atol=1e-4), np.abs(again - chunks[0]).max()
    client.reset()  # openpi's reset() sends nothing; the server's convention is above.

    # A new connection is a new episode.
    other = websocket_client_policy.WebsocketClientPolicy(host=args.host, port=args.port)
    fresh = check_reply(other.infer(seq[0]), chunk, dim)
    assert np.allclose(fresh, chunks[0], atol=1e-4), np.abs(fresh - chunks[0]).max()
    # Float images in [0, 1] are accepted as well.
    as_float = dict(seq[1])
    as_float["observation/image"] = seq[1]["observation/image"].astype(np.float32) / 255.0
    check_reply(other.infer(as_float), chunk, dim)

    # A bad observation raises with the server's message (text frame, then close 1011).
    bad = dict(seq[0])
    bad["observation/state"] = np.zeros(7)
    try:
        other.infer(bad)
    except RuntimeError as e:
        assert "observation/state: expected 8 values, found 7" in str(e), str(e)
    else:
        raise AssertionError("a 7-value state was accepted")

    print(f"openpi-client check OK: {len(seq) + 2} steps on one connection, reset, fresh connection, error frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
