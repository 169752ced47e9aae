"""px4_bridge: fly the tuned ESO + geometric controller on PX4 over MAVLink (README.md).

Nothing is imported here, so ``import px4_bridge.link`` does not pull in torch and
``python -m px4_bridge.peer`` starts without the evaluation stack. Entry points:
``link.MavLink``, ``params.ParamClient`` / ``params.mc_gains``, ``offboard.OffboardLoop`` /
``offboard.OffboardSession``, ``backend.PX4Backend`` (``conf/backend/px4.yaml``) and the
test peer ``peer.Px4Peer`` (the ``peer`` subpackage, ``python -m px4_bridge.peer``).
"""
