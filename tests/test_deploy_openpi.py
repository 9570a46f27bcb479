"""openpi's own client (``openpi-client`` 0.1.2, ``WebsocketClientPolicy``) against a live
``mobilevla serve`` on loopback: the metadata, ``Authorization: Api-Key``, bin-keyed
msgpack-numpy arrays, the observation key mapping and the reply layout."""

import numpy as np
import pytest

websocket_client_policy = pytest.importorskip("openpi_client.websocket_client_policy")

from mobilevla.deploy import openpi  # noqa: E402
from mobilevla.deploy import protocol as P  # noqa: E402
from mobilevla.deploy.client import PolicyClient  # noqa: E402
from mobilevla.deploy.config import ServerConfig  # noqa: E402
from mobilevla.deploy.server import run_server_in_thread  # noqa: E402


@pytest.fixture(scope="module")
def backend(deploy_backend):
    return deploy_backend


def _openpi_obs(seed=0, size=96):
    rng = np.random.default_rng(seed)
    return {
        "observation/image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "observation/depth": rng.uniform(0.3, 4.0, (size, size)).astype(np.float32),
        "observation/state": np.zeros(7, np.float32),  # ignored
        "prompt": "walk forward to the door",
    }


def test_openpi_client_gets_actions_behavior_and_reasoning(backend):
    with run_server_in_thread(backend, ServerConfig(port=0), api_key="k3y") as h:
        policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=h.port, api_key="k3y")
        meta = policy.get_server_metadata()
        assert meta["protocol"] == "mobilevla-policy" and "observation_spec" in meta
        obs = _openpi_obs()
        out = policy.infer(obs)
        assert isinstance(out["actions"], np.ndarray) and out["actions"].shape == (1, 3)
        assert out["actions"].dtype == np.float32 and np.isfinite(out["actions"]).all()
        assert out["behavior"] in meta["behaviors"] and isinstance(out["reasoning"], str)
        # the same model through our own envelope, with the observation mapped as documented
        ours = PolicyClient(h.url, api_key="k3y")
        ours.connect()
        wire = openpi.openpi_to_wire(obs, meta["observation_spec"])
        direct = ours.infer(wire, obs["prompt"])
        assert direct.action.behavior == out["behavior"] and direct.reasoning == out["reasoning"]
        np.testing.assert_allclose(out["actions"][0], np.asarray(direct.action.velocity, np.float32), rtol=0, atol=1e-6)
        # an openpi request with a bad observation: openpi's client raises the server's error text
        with pytest.raises(RuntimeError, match="bad_observation"):
            policy.infer({"observation/image": np.zeros((4, 4), np.float32), "prompt": "go"})
        with pytest.raises(RuntimeError, match="bad_request"):
            policy.infer({**obs, "prompt": ""})
        # and the connection still serves
        assert policy.infer(_openpi_obs(seed=1))["actions"].shape == (1, 3)
        ours.close()


def test_openpi_client_with_a_wrong_key_is_refused(backend):
    from websockets.exceptions import InvalidStatus

    with run_server_in_thread(backend, ServerConfig(port=0), api_key="k3y") as h:
        with pytest.raises(InvalidStatus) as e:
            websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=h.port, api_key="wrong")
        assert e.value.response.status_code == 401


def test_bin_keyed_arrays_decode_like_str_keyed_ones():
    from openpi_client import msgpack_numpy

    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    frame = msgpack_numpy.packb({"x": a, "s": np.float32(2.5), "i": np.int64(7)})
    got = P.unpackb(frame)
    np.testing.assert_array_equal(got["x"], a)
    assert got["s"] == 2.5 and got["i"] == 7
    np.testing.assert_array_equal(P.unpackb(P.packb({"x": a}))["x"], a)
    # openpi's own decoder reads our openpi replies
    back = msgpack_numpy.unpackb(openpi.packb({"actions": a}))
    np.testing.assert_array_equal(back["actions"], a)


def test_openpi_mode_can_be_switched_off(backend):
    from openpi_client import msgpack_numpy

    with run_server_in_thread(backend, ServerConfig(port=0, openpi=False)) as h:
        c = PolicyClient(h.url)
        c.connect()
        reply = c.send_raw(msgpack_numpy.packb(_openpi_obs()))
        assert reply["type"] == "error" and reply["code"] == P.ERR_BAD_REQUEST
        c.close()
