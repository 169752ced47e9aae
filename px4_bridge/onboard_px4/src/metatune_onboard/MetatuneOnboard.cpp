/* metatune_onboard: see MetatuneOnboard.hpp and px4_bridge/onboard_protocol.py. */
#include "MetatuneOnboard.hpp"

#include <px4_platform_common/getopt.h>
#include <px4_platform_common/log.h>

#include <math.h>
#include <string.h>

namespace
{
// data[] offsets of onboard_protocol.py
constexpr int REF_N = 0, REF_DIGEST = 1, REF_S0 = 2;
constexpr int GAINS_FLAGS = 0, GAINS_DIGEST = 1, GAINS_G = 2, GAINS_TIMEOUT_MS = 21;
constexpr int ST_XH = 0, ST_U = 28, ST_TICKS = 32, ST_REF_AHEAD_MS = 33, ST_GAINS_AGE_MS = 34, ST_DIGEST = 35,
	      ST_FALLBACKS = 36, ST_Y = 37, ST_GAINS_LATENCY_MS = 52, ST_GAINS_SEQ = 53;
constexpr int GAINS_STREAM = 1;
// PX4's custom modes (commander/px4_custom_mode.h), for VEHICLE_CMD_DO_SET_MODE
constexpr float MAIN_MODE_AUTO = 4.f, SUB_MODE_LOITER = 3.f, SUB_MODE_LAND = 6.f;

bool named(const metatune_in_s &in, const char *name)
{
	return strncmp(in.name, name, sizeof(in.name)) == 0;
}

// float -> integer casts only inside the integer's range (out of range, NaN: undefined in C++)
bool digest_ok(float d)
{
	return d >= 0.f && d < 16777216.f && (uint32_t)d == (uint32_t)MT_DIGEST;
}

int small_int(float v, int hi)
{
	return (v >= 0.f && v <= (float)hi) ? (int)v : -1;
}

float clampf(float v, float lo, float hi)
{
	return v < lo ? lo : (v > hi ? hi : v);
}
} // namespace

MetatuneOnboard::MetatuneOnboard(bool land_on_fallback) :
	ScheduledWorkItem(MODULE_NAME, px4::wq_configurations::rate_ctrl),
	_land_on_fallback(land_on_fallback)
{
}

MetatuneOnboard::~MetatuneOnboard()
{
	perf_free(_loop_perf);
	perf_free(_late_ref_perf);
	perf_free(_refused_perf);
}

bool MetatuneOnboard::init()
{
	reset();

	// the artefact's control period, on PX4's clock (lockstep SITL: simulated time)
	ScheduleOnInterval(MT_DT_US);
	return true;
}

void MetatuneOnboard::reset()
{
	_state = State::IDLE;
	_started = false;
	_have_gains = false;
	_gains_stream = false;
	_ticks = 0;

	for (auto &v : _xh) { v = (real)NAN; }  // forgotten: mt_state reports no estimate until the next flight

	for (auto &v : _u) { v = (real)NAN; }

	for (auto &s : _ring) { s.t = 0; }

	for (auto &p : _pending) { p.valid = false; }
}

void MetatuneOnboard::take_ref(hrt_abstime t, const float *r)
{
	Sample &s = _ring[(t / MT_DT_US) % RING];
	s.t = t;

	for (int i = 0; i < MT_REF_DIM; ++i) { s.r[i] = (real)r[i]; }
}

const MetatuneOnboard::Sample *MetatuneOnboard::ref_at(hrt_abstime now) const
{
	// the newest sample at most half a period ahead of now, if not older than the timeout
	const Sample *best = nullptr;

	for (const auto &s : _ring) {
		if (s.t != 0 && s.t <= now + MT_DT_US / 2 && (best == nullptr || s.t > best->t)) { best = &s; }
	}

	if (best == nullptr || now > best->t + _ref_timeout) { return nullptr; }

	return best;
}

hrt_abstime MetatuneOnboard::newest_ref() const
{
	hrt_abstime t = 0;

	for (const auto &s : _ring) { t = s.t > t ? s.t : t; }

	return t;
}

void MetatuneOnboard::handle(const metatune_in_s &in, hrt_abstime now)
{
	if (named(in, "mt_stop")) {
		// the companion hands over itself (its own setpoints and mode command follow): no mode
		// command from here, which could land after the companion's and undo it
		reset();
		return;
	}

	const bool ref = named(in, "mt_ref"), gains = named(in, "mt_gains");

	if (!ref && !gains) { return; }

	if (!digest_ok(in.data[ref ? REF_DIGEST : GAINS_DIGEST])) {
		perf_count(_refused_perf);

		// a stream for another build never flies; one stray message does not stop a flight
		if (_state == State::IDLE || _state == State::READY) { _state = State::REFUSED; }

		return;
	}

	if (ref) {
		const int n = small_int(in.data[REF_N], 2);

		for (int i = 0; i < n; ++i) {
			const float *r = &in.data[REF_S0 + i * MT_REF_DIM];
			bool finite = true;

			for (int j = 0; j < MT_REF_DIM; ++j) { finite = finite && PX4_ISFINITE(r[j]); }

			if (finite) { take_ref(in.time_usec + (hrt_abstime)i * MT_DT_US, r); }

			else { perf_count(_refused_perf); }
		}

		return;
	}

	const int flags = small_int(in.data[GAINS_FLAGS], 255);
	const float timeout_ms = in.data[GAINS_TIMEOUT_MS];

	if (flags < 0 || !(timeout_ms >= 0.f && timeout_ms <= 10000.f)) {
		perf_count(_refused_perf);  // not a message of this protocol
		return;
	}

	for (int i = 0; i < MT_GAIN_DIM; ++i) {
		if (!PX4_ISFINITE(in.data[GAINS_G + i])) { perf_count(_refused_perf); return; }
	}

	// gains: wait for their time in a free (or the oldest) slot
	Pending *slot = &_pending[0];

	for (auto &p : _pending) {
		if (!p.valid) { slot = &p; break; }

		if (p.t < slot->t) { slot = &p; }
	}

	slot->valid = true;
	slot->t = in.time_usec;
	slot->rx = in.timestamp;
	slot->seq = in.id;
	slot->stream = (flags & GAINS_STREAM) != 0;
	slot->timeout = (hrt_abstime)(timeout_ms * 1000.f);

	for (int i = 0; i < MT_GAIN_DIM; ++i) { slot->g[i] = (real)in.data[GAINS_G + i]; }
}

void MetatuneOnboard::apply_pending_gains(hrt_abstime now)
{
	// the latest of those whose time has come
	Pending *use = nullptr;

	for (auto &p : _pending) {
		if (p.valid && p.t <= now && (use == nullptr || p.t >= use->t)) { use = &p; }
	}

	if (use == nullptr) { return; }

	for (auto &p : _pending) {
		if (p.valid && p.t <= use->t) { p.valid = false; }
	}

	memcpy(_gains, use->g, sizeof(_gains));

	if (!_have_gains) { memcpy(_gains_prev, _gains, sizeof(_gains)); }

	_have_gains = true;
	_gains_stream = use->stream;
	_gains_timeout = use->timeout;
	_gains_since = now;
	_gains_latency_ms = use->t == 0 ? NAN : (float)((double)((int64_t)use->rx - (int64_t)use->t) * 1e-3);
	_gains_seq = use->seq;
}

bool MetatuneOnboard::measure(real y[MT_Y_DIM])
{
	if (!_lpos.xy_valid || !_lpos.z_valid || _att.timestamp == 0 || _rate.timestamp == 0) { return false; }

	y[0] = (real)_lpos.x;
	y[1] = (real)_lpos.y;
	y[2] = (real)_lpos.z;
	// R (body FRD -> world NED, row-major) of q = (w, x, y, z)
	const real w = (real)_att.q[0], a = (real)_att.q[1], b = (real)_att.q[2], c = (real)_att.q[3];
	real *R = y + 3;
	R[0] = w * w + a * a - b * b - c * c;
	R[1] = 2 * (a * b - w * c);
	R[2] = 2 * (a * c + w * b);
	R[3] = 2 * (a * b + w * c);
	R[4] = w * w - a * a + b * b - c * c;
	R[5] = 2 * (b * c - w * a);
	R[6] = 2 * (a * c - w * b);
	R[7] = 2 * (b * c + w * a);
	R[8] = w * w - a * a - b * b + c * c;

	for (int i = 0; i < 3; ++i) { y[12 + i] = (real)_rate.xyz[i]; }

	return true;
}

void MetatuneOnboard::fall_back(State why, hrt_abstime now)
{
	// PX4's own controller takes over; if this command is lost, OFFBOARD's loss failsafe does
	// (COM_OF_LOSS_T: nothing publishes offboard_control_mode from here on)
	vehicle_command_s cmd{};
	cmd.timestamp = now;
	cmd.command = vehicle_command_s::VEHICLE_CMD_DO_SET_MODE;
	cmd.param1 = 1.f; // MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
	cmd.param2 = MAIN_MODE_AUTO;
	cmd.param3 = (why == State::DIVERGED || _land_on_fallback) ? SUB_MODE_LAND : SUB_MODE_LOITER;
	cmd.target_system = _status.system_id;
	cmd.target_component = _status.component_id;
	cmd.source_system = _status.system_id;
	cmd.source_component = _status.component_id;
	cmd.confirmation = 0;
	cmd.from_external = false;
	_cmd_pub.publish(cmd);
	_state = why;
	++_fallbacks;
	PX4_WARN("%s after %u ticks: %s", why == State::DIVERGED ? "diverged" : "stale stream", (unsigned)_ticks,
		 cmd.param3 > 5.f ? "AUTO.LAND" : "AUTO.LOITER");
}

void MetatuneOnboard::publish_setpoints(const real u[MT_U_DIM], hrt_abstime now, hrt_abstime sample)
{
	vehicle_thrust_setpoint_s thrust{};
	thrust.timestamp_sample = sample;
	thrust.xyz[0] = 0.f;
	thrust.xyz[1] = 0.f;
	thrust.xyz[2] = -clampf((float)(u[0] / (real)MT_THRUST_NORM_N), 0.f, 1.f);  // f >= 0 along -b3
	thrust.timestamp = now;
	_thrust_pub.publish(thrust);

	vehicle_torque_setpoint_s torque{};
	torque.timestamp_sample = sample;
	const real scale[3] = {(real)MT_TORQUE_SCALE_X, (real)MT_TORQUE_SCALE_Y, (real)MT_TORQUE_SCALE_Z};

	for (int i = 0; i < 3; ++i) { torque.xyz[i] = clampf((float)(u[1 + i] / scale[i]), -1.f, 1.f); }

	torque.timestamp = now;
	_torque_pub.publish(torque);
}

void MetatuneOnboard::publish_state(hrt_abstime now, const real y[MT_Y_DIM])
{
	debug_array_s st{};
	st.timestamp = now;
	st.id = (uint16_t)_state;
	strncpy(st.name, "mt_state", sizeof(st.name) - 1);

	for (int i = 0; i < MT_XH_DIM; ++i) { st.data[ST_XH + i] = (float)_xh[i]; }

	for (int i = 0; i < MT_U_DIM; ++i) { st.data[ST_U + i] = (float)_u[i]; }

	st.data[ST_TICKS] = (float)_ticks;
	const hrt_abstime newest = newest_ref();
	st.data[ST_REF_AHEAD_MS] = newest == 0 ? NAN : (float)((double)((int64_t)newest - (int64_t)now) * 1e-3);
	st.data[ST_GAINS_AGE_MS] = _have_gains ? (float)((double)(now - _gains_since) * 1e-3) : NAN;
	st.data[ST_DIGEST] = (float)MT_DIGEST;
	st.data[ST_FALLBACKS] = (float)_fallbacks;

	for (int i = 0; i < MT_Y_DIM; ++i) { st.data[ST_Y + i] = (float)y[i]; }

	st.data[ST_GAINS_LATENCY_MS] = _gains_latency_ms;
	st.data[ST_GAINS_SEQ] = (float)_gains_seq;

	_state_pub.publish(st);
}

void MetatuneOnboard::Run()
{
	if (should_exit()) {
		ScheduleClear();
		exit_and_cleanup();
		return;
	}

	perf_begin(_loop_perf);
	const hrt_abstime now = hrt_absolute_time();

	_vcm_sub.update(&_vcm);
	_status_sub.update(&_status);
	_lpos_sub.update(&_lpos);
	_att_sub.update(&_att);
	_rate_sub.update(&_rate);

	metatune_in_s in;

	while (_in_sub.update(&in)) { handle(in, now); }

	apply_pending_gains(now);

	real y[MT_Y_DIM];

	for (auto &v : y) { v = (real)NAN; }

	const bool measured = measure(y) && now < _lpos.timestamp + MT_ESTIMATE_TIMEOUT_US;
	const Sample *ref = ref_at(now);

	if (ref == nullptr && _state == State::ENGAGED) { perf_count(_late_ref_perf); }

	const bool gains_fresh = _have_gains && !(_gains_stream && now > _gains_since + _gains_timeout);
	const bool flying_ours = _vcm.flag_armed && _vcm.flag_control_offboard_enabled && !_vcm.flag_control_rates_enabled
				 && _vcm.flag_control_allocation_enabled;

	switch (_state) {
	case State::IDLE:
	case State::READY:
		_state = (measured && ref != nullptr && gains_fresh) ? State::READY : State::IDLE;

		if (_state == State::READY && flying_ours) {
			_state = State::ENGAGED;
			_started = false;
			_ticks = 0;
		}

		break;

	case State::ENGAGED:
		if (!flying_ours) {
			// PX4 left OFFBOARD or disarmed: it is in charge; the next entry starts a fresh estimate
			_state = State::IDLE;
			_started = false;

		} else if (!gains_fresh || ref == nullptr || !measured) {
			fall_back(State::FALLBACK, now);
		}

		break;

	default:  // FALLBACK, DIVERGED, REFUSED: latched until mt_stop
		break;
	}

	if (_state == State::READY || _state == State::ENGAGED) {
		offboard_control_mode_s ocm{};
		ocm.thrust_and_torque = true;
		ocm.timestamp = now;
		_ocm_pub.publish(ocm);
	}

	if (_state == State::ENGAGED) {
		int flags = MT_CONTROL;

		if (!_started) {
			mt_initial(y, ref->r, _xh);  // the ESO starts on this measurement, at the reference's v and a
			_started = true;

		} else {
			flags |= MT_OBSERVE;
		}

		const int diverged = mt_step(_xh, _u, y, _gains_prev + MT_PSI_OFFSET, ref->r, _gains + MT_THETA_OFFSET,
					     flags, _xh, _u, nullptr, nullptr);

		if (diverged) {
			fall_back(State::DIVERGED, now);

		} else {
			publish_setpoints(_u, now, _rate.timestamp_sample);
			++_ticks;
		}

		memcpy(_gains_prev, _gains, sizeof(_gains));
	}

	publish_state(now, y);
	perf_end(_loop_perf);
}

int MetatuneOnboard::task_spawn(int argc, char *argv[])
{
	bool land = false;
	int myoptind = 1;
	int ch;
	const char *myoptarg = nullptr;

	while ((ch = px4_getopt(argc, argv, "l", &myoptind, &myoptarg)) != EOF) {
		if (ch == 'l') {
			land = true;

		} else {
			print_usage("unknown option");
			return PX4_ERROR;
		}
	}

	MetatuneOnboard *instance = new MetatuneOnboard(land);

	if (instance) {
		_object.store(instance);
		_task_id = task_id_is_work_queue;

		if (instance->init()) {
			return PX4_OK;
		}

	} else {
		PX4_ERR("alloc failed");
	}

	delete instance;
	_object.store(nullptr);
	_task_id = -1;
	return PX4_ERROR;
}

int MetatuneOnboard::print_status()
{
	static const char *names[] = {"IDLE", "READY", "ENGAGED", "FALLBACK", "DIVERGED", "REFUSED"};
	PX4_INFO("state %s, ticks %u, fall-backs %u, digest %u, dt %u us, %s", names[(int)_state], (unsigned)_ticks,
		 (unsigned)_fallbacks, (unsigned)MT_DIGEST, (unsigned)MT_DT_US, MT_DESCRIBE);
	perf_print_counter(_loop_perf);
	perf_print_counter(_late_ref_perf);
	perf_print_counter(_refused_perf);
	return 0;
}

int MetatuneOnboard::custom_command(int argc, char *argv[])
{
	return print_usage("unknown command");
}

int MetatuneOnboard::print_usage(const char *reason)
{
	if (reason) {
		PX4_WARN("%s\n", reason);
	}

	PRINT_MODULE_DESCRIPTION(
		R"DESCR_STR(
### Description
The tuned ESO + geometric controller of a metatune_torch artefact, generated as C++ from its torch
modules, flown at the artefact's control period on PX4's estimate. The companion streams the
reference and the gains (DEBUG_FLOAT_ARRAY "mt_ref" / "mt_gains", px4_bridge/onboard_protocol.py);
while armed in OFFBOARD the module publishes thrust and torque setpoints to the control allocator,
and PX4's rate and attitude controllers stand aside. A stale stream hands over to AUTO.LOITER
(AUTO.LAND with -l), a diverging estimate to AUTO.LAND.
)DESCR_STR");

	PRINT_MODULE_USAGE_NAME("metatune_onboard", "controller");
	PRINT_MODULE_USAGE_COMMAND("start");
	PRINT_MODULE_USAGE_PARAM_FLAG('l', "land (not loiter) on a stale stream", true);
	PRINT_MODULE_USAGE_DEFAULT_COMMANDS();
	return 0;
}

extern "C" __EXPORT int metatune_onboard_main(int argc, char *argv[])
{
	return MetatuneOnboard::main(argc, argv);
}
