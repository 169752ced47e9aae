"""The PX4 backend's settings have one default: ``conf/backend/px4.yaml`` (what ``evaluate.py
backend=px4`` flies) and ``OffboardConfig`` (what ``PX4Backend(...)`` flies from Python, the
benchmarks included) must not drift apart. The setpoint and estimate rates are why: flown on
the PX4 peer at 4 m/s, a 100 Hz setpoint hold behind the 200 Hz controller and 100 Hz ODOMETRY
resampled from PX4's 8 ms EKF grid doubled the tuned policy's error (px4_bridge/README.md)."""
import dataclasses
import os

import pytest

from px4_bridge.offboard import OffboardConfig, send_every

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _backend_cfg():
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf
    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base="1.3"):
        cfg = compose(config_name="evaluate", overrides=["backend=px4"])
    return OmegaConf.to_container(cfg.backend, resolve=False)


def test_yaml_and_dataclass_defaults_agree():
    yaml = _backend_cfg()
    shared = [f for f in dataclasses.fields(OffboardConfig) if f.name in yaml]
    # most of the loop's settings are spelled out in the yaml; a rename would empty this list
    assert len(shared) >= 15, sorted(yaml)
    differ = {f.name: (yaml[f.name], f.default) for f in shared if yaml[f.name] != f.default}
    assert not differ, f"conf/backend/px4.yaml vs OffboardConfig defaults: {differ}"


@pytest.mark.parametrize("dt", [0.005, 0.01])
def test_default_setpoints_every_tick_and_estimates_at_the_ekf_rate(dt):
    cfg = OffboardConfig()
    assert send_every(cfg.setpoint_rate_hz, dt) == 1
    assert send_every(100.0, 0.005) == 2 and send_every(50.0, 0.005) == 4
    assert cfg.estimate_rate_hz == pytest.approx(1.0 / 0.008)
