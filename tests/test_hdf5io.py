import json

import h5py
import numpy as np
import pytest

from fgbench.hdf5io import DatasetError, Episode, read_dataset, validate, write_dataset

ENV_ARGS = {"env_name": "Lift", "type": 1, "env_kwargs": {"robots": ["Panda"]}}


def _episode(n, seed, images=False):
    rng = np.random.default_rng(seed)
    obs = {"robot0_eef_pos": rng.normal(size=(n, 3)), "object": rng.normal(size=(n, 10))}
    if images:
        obs["agentview_image"] = rng.integers(0, 255, size=(n, 84, 84, 3), dtype=np.uint8)
    return Episode(
        obs=obs, next_obs={k: v + 1 for k, v in obs.items()}, actions=rng.uniform(-1, 1, size=(n, 7)),
        rewards=np.zeros(n), dones=np.eye(n)[-1].astype(int), states=rng.normal(size=(n, 32)),
        extra={"features": rng.normal(size=(n, 12)).astype(np.float32)}, attrs={"seed": seed, "success": True},
    )


def test_round_trip_in_robomimic_layout(tmp_path):
    eps = [_episode(5, 0), _episode(8, 1), _episode(3, 2)]
    path = write_dataset(tmp_path / "d.hdf5", eps, ENV_ARGS, masks={"train": [0, 2], "valid": [1]})
    with h5py.File(path) as f:  # the raw layout robomimic reads
        assert f["data"].attrs["total"] == 16
        assert json.loads(f["data"].attrs["env_args"])["env_name"] == "Lift"
        assert f["data/demo_1/actions"].shape == (8, 7)
        assert f["data/demo_1"].attrs["num_samples"] == 8
        assert set(f["data/demo_0/obs"]) == {"robot0_eef_pos", "object"}
        assert [m.decode() for m in f["mask/train"][()]] == ["demo_0", "demo_2"]
    back = read_dataset(path, with_next_obs=True, extra_keys=("features",))
    for a, b in zip(eps, back):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.obs["object"], b.obs["object"])
        np.testing.assert_array_equal(a.next_obs["object"], b.next_obs["object"])
        np.testing.assert_array_equal(a.extra["features"], b.extra["features"])
        assert b.attrs["seed"] == a.attrs["seed"]
    assert [len(e) for e in read_dataset(path, filter_key="valid")] == [8]


def test_frames_can_link_to_an_image_observation(tmp_path):
    ep = _episode(4, 0, images=True)
    ep.extra["frames"] = ep.obs["agentview_image"]
    path = write_dataset(tmp_path / "d.hdf5", [ep], ENV_ARGS, link_frames_to="agentview_image")
    with h5py.File(path) as f:
        assert isinstance(f["data/demo_0"].get("frames", getlink=True), h5py.SoftLink)
    [back] = read_dataset(path, extra_keys=("frames",))
    np.testing.assert_array_equal(back.extra["frames"], ep.obs["agentview_image"])


def _robomimic_file(path, n_demos=3):
    """A file laid out as robomimic's low_dim_v15.hdf5, written with plain h5py (not our writer)."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        total = 0
        for i in range(n_demos):
            n = 10 + i
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = n
            g.attrs["model_file"] = "<mujoco/>"
            g["actions"] = np.zeros((n, 7))
            g["rewards"] = np.zeros(n)
            g["dones"] = np.zeros(n)
            g["states"] = np.zeros((n, 45))
            for key, d in (("object", 10), ("robot0_eef_pos", 3), ("robot0_eef_quat", 4), ("robot0_gripper_qpos", 2)):
                g[f"obs/{key}"] = np.zeros((n, d))
                g[f"next_obs/{key}"] = np.zeros((n, d))
            total += n
        data.attrs["total"] = total
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {"control_freq": 20}})
        f["mask/train"] = np.array([b"demo_0", b"demo_1"])
        f["mask/valid"] = np.array([b"demo_2"])


def test_import_accepts_a_robomimic_file(tmp_path):
    _robomimic_file(tmp_path / "low_dim_v15.hdf5")
    summary = validate(tmp_path / "low_dim_v15.hdf5")
    assert summary["demos"] == 3 and summary["samples"] == 33 and summary["env_name"] == "Lift"
    assert summary["masks"] == {"train": 2, "valid": 1}
    eps = read_dataset(tmp_path / "low_dim_v15.hdf5", obs_keys=["object"], filter_key="train")
    assert [len(e) for e in eps] == [10, 11]


def test_malformed_file_lists_every_problem(tmp_path):
    path = tmp_path / "bad.hdf5"
    _robomimic_file(path)
    with h5py.File(path, "a") as f:
        del f["data/demo_1/states"]
        del f["data/demo_2/obs/object"]
        del f["data/demo_0/rewards"]
        f["data/demo_0/rewards"] = np.zeros(3)  # wrong length
        f["data"].attrs["total"] = 999
        f["mask/test"] = np.array([b"demo_7"])
        del f["data"].attrs["env_args"]
    with pytest.raises(DatasetError) as err:
        validate(path)
    msg = str(err.value)
    for expected in ("data/demo_1/states is missing", "data/demo_0/rewards has 3 rows, num_samples is 10",
                     "data/demo_2/obs has keys", "data.attrs['total'] is 999", "mask/test names demos",
                     "env_args'] is missing"):
        assert expected in msg, expected


def test_truncated_and_non_hdf5_files_fail_clearly(tmp_path):
    path = write_dataset(tmp_path / "d.hdf5", [_episode(50, 0)], ENV_ARGS)
    data = path.read_bytes()
    (tmp_path / "trunc.hdf5").write_bytes(data[: len(data) // 3])
    with pytest.raises(DatasetError, match="truncated, corrupt or not HDF5"):
        validate(tmp_path / "trunc.hdf5")
    (tmp_path / "text.hdf5").write_text("not a dataset")
    with pytest.raises(DatasetError, match="truncated, corrupt or not HDF5"):
        read_dataset(tmp_path / "text.hdf5")
    with h5py.File(tmp_path / "nodata.hdf5", "w") as f:
        f["x"] = 1
    with pytest.raises(DatasetError, match="no 'data' group"):
        validate(tmp_path / "nodata.hdf5")
    with pytest.raises(DatasetError, match="obs keys \\['nope'\\] are not in the file"):
        read_dataset(path, obs_keys=["nope"])


def test_failed_write_leaves_no_file(tmp_path):
    bad = _episode(3, 0)
    bad.obs["object"] = np.array([object()] * 3)  # h5py cannot store Python objects
    with pytest.raises(TypeError):
        write_dataset(tmp_path / "d.hdf5", [_episode(3, 1), bad], ENV_ARGS)
    assert list(tmp_path.iterdir()) == []


def test_atomic_write_leaves_no_partial_file_and_normal_permissions(tmp_path):
    import os

    from fgbench.cache import atomic_path

    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert not target.exists() and list(tmp_path.iterdir()) == []
    with atomic_path(target) as tmp:
        tmp.write_text("done")
    umask = os.umask(0)
    os.umask(umask)
    assert target.read_text() == "done"
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's private 0600
