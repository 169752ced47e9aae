/* metatune_onboard: the tuned ESO + geometric controller of a metatune_torch artefact, flown inside
 * PX4 at the artefact's control period (issue 23).
 *
 * The maths is not written here: metatune_step.{h,cpp} is C++ generated from the torch modules
 * (metatune_torch.step_codegen) and metatune_onboard_config.h holds the vehicle constants and the
 * step's digest (python -m px4_bridge.onboard_build). This file is the glue: PX4's estimate in,
 * thrust and torque setpoints out, the reference and the gains from the companion, and the
 * fall-backs. The message layouts are px4_bridge/onboard_protocol.py's (same offsets below).
 *
 * Frames: PX4's own, which are the package's: world NED, body FRD, SI units.
 */
#pragma once

#include <px4_platform_common/defines.h>
#include <px4_platform_common/module.h>
#include <px4_platform_common/posix.h>
#include <px4_platform_common/px4_work_queue/ScheduledWorkItem.hpp>

#include <drivers/drv_hrt.h>
#include <lib/perf/perf_counter.h>

#include <uORB/Publication.hpp>
#include <uORB/Subscription.hpp>
#include <uORB/topics/debug_array.h>
#include <uORB/topics/metatune_in.h>
#include <uORB/topics/offboard_control_mode.h>
#include <uORB/topics/vehicle_angular_velocity.h>
#include <uORB/topics/vehicle_attitude.h>
#include <uORB/topics/vehicle_command.h>
#include <uORB/topics/vehicle_control_mode.h>
#include <uORB/topics/vehicle_local_position.h>
#include <uORB/topics/vehicle_status.h>
#include <uORB/topics/vehicle_thrust_setpoint.h>
#include <uORB/topics/vehicle_torque_setpoint.h>

#include "metatune_onboard_config.h"
#include "metatune_step.h"

using namespace time_literals;

class MetatuneOnboard : public ModuleBase<MetatuneOnboard>, public px4::ScheduledWorkItem
{
public:
	explicit MetatuneOnboard(bool land_on_fallback);
	~MetatuneOnboard() override;

	static int task_spawn(int argc, char *argv[]);
	static int custom_command(int argc, char *argv[]);
	static int print_usage(const char *reason = nullptr);

	bool init();
	int print_status() override;

	// onboard_protocol.STATES
	enum class State : uint16_t { IDLE = 0, READY, ENGAGED, FALLBACK, DIVERGED, REFUSED };

private:
	void Run() override;

	using real = MT_REAL;
	static constexpr int RING = 64;           // reference samples held (320 ms at 5 ms)

	struct Sample {
		hrt_abstime t{0};                    // PX4 time of the sample, µs (0: empty)
		real r[MT_REF_DIM] {};
	};

	void handle(const metatune_in_s &in, hrt_abstime now);
	void take_ref(hrt_abstime t, const float *r);
	const Sample *ref_at(hrt_abstime now) const;
	hrt_abstime newest_ref() const;
	bool measure(real y[MT_Y_DIM]);
	void apply_pending_gains(hrt_abstime now);
	void fall_back(State why, hrt_abstime now);
	void publish_setpoints(const real u[MT_U_DIM], hrt_abstime now, hrt_abstime sample);
	void publish_state(hrt_abstime now, const real y[MT_Y_DIM]);
	void reset();

	const bool _land_on_fallback;

	uORB::Subscription _in_sub{ORB_ID(metatune_in)};
	uORB::Subscription _lpos_sub{ORB_ID(vehicle_local_position)};
	uORB::Subscription _att_sub{ORB_ID(vehicle_attitude)};
	uORB::Subscription _rate_sub{ORB_ID(vehicle_angular_velocity)};
	uORB::Subscription _vcm_sub{ORB_ID(vehicle_control_mode)};
	uORB::Subscription _status_sub{ORB_ID(vehicle_status)};

	uORB::Publication<offboard_control_mode_s> _ocm_pub{ORB_ID(offboard_control_mode)};
	uORB::Publication<vehicle_thrust_setpoint_s> _thrust_pub{ORB_ID(vehicle_thrust_setpoint)};
	uORB::Publication<vehicle_torque_setpoint_s> _torque_pub{ORB_ID(vehicle_torque_setpoint)};
	uORB::Publication<vehicle_command_s> _cmd_pub{ORB_ID(vehicle_command)};
	uORB::Publication<debug_array_s> _state_pub{ORB_ID(debug_array)};

	vehicle_local_position_s _lpos{};
	vehicle_attitude_s _att{};
	vehicle_angular_velocity_s _rate{};
	vehicle_control_mode_s _vcm{};
	vehicle_status_s _status{};

	State _state{State::IDLE};
	Sample _ring[RING] {};

	// gains: in use (theta of this tick, psi of the last) and the next ones waiting for their time
	bool _have_gains{false};
	bool _gains_stream{false};
	hrt_abstime _gains_timeout{0};             // µs; 0: fixed gains, never stale
	hrt_abstime _gains_since{0};               // when the gains in use were applied
	real _gains[MT_GAIN_DIM] {};
	real _gains_prev[MT_GAIN_DIM] {};
	float _gains_latency_ms{NAN};             // stamp -> receipt of the gains in use
	uint16_t _gains_seq{0};
	static constexpr int PENDING = 4;
	struct Pending {
		hrt_abstime t{0};
		hrt_abstime rx{0};                   // when PX4 received it
		uint16_t seq{0};
		bool valid{false};
		bool stream{false};
		hrt_abstime timeout{0};
		real g[MT_GAIN_DIM] {};
	} _pending[PENDING] {};

	// the loop
	bool _started{false};                     // the estimate holds the flight's state
	real _xh[MT_XH_DIM] {};                   // NaN until a flight starts it (reset())
	real _u[MT_U_DIM] {};
	uint32_t _ticks{0};
	uint32_t _fallbacks{0};
	hrt_abstime _ref_timeout{MT_REF_TIMEOUT_US};

	perf_counter_t _loop_perf{perf_alloc(PC_ELAPSED, MODULE_NAME": step")};
	perf_counter_t _late_ref_perf{perf_alloc(PC_COUNT, MODULE_NAME": ticks without a fresh sample")};
	perf_counter_t _refused_perf{perf_alloc(PC_COUNT, MODULE_NAME": messages of another digest")};
};
