# metatune_onboard: the tuned ESO + geometric controller inside PX4 (px4_bridge/onboard_protocol.py).
# metatune_step.{h,cpp} and metatune_onboard_config.h are GENERATED (python -m px4_bridge.onboard_build);
# -ffp-contract=off keeps the eager ops' rounding (no FMA contraction), as the generator asks.
px4_add_module(
	MODULE modules__metatune_onboard
	MAIN metatune_onboard
	COMPILE_FLAGS
		-ffp-contract=off
	SRCS
		MetatuneOnboard.cpp
		MetatuneOnboard.hpp
		metatune_step.cpp
		metatune_step.h
		metatune_onboard_config.h
	EXTERNAL
)
