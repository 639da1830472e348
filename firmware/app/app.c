#include "app.h"
#include "uprise_law.h"
#include "uprise_proto.h"
#include "compact.h"

#define PART_STATE_X  (1u << 0)
#define PART_STATE_TH (1u << 1)
#define PART_REF_X    (1u << 2)
#define PART_REF_A    (1u << 3)
#define PART_REF_P    (1u << 4)
#define PARTS_ALL     (PART_STATE_X | PART_STATE_TH | PART_REF_X | PART_REF_A | PART_REF_P)
#define STATUS_PERIOD_TICKS 100u
/* Freshness (docs/firmware.md, "Freshness"). Pending parts as old as the timeout are
 * dropped, whether or not a step has run yet (after the first step TIMEOUT drops them at
 * the same tick). Not one period: ticks can come in bursts (a busy main loop catches up,
 * the host port's clock jumps in a UML guest), and the six frames of a classic step
 * already take most of a period on a 1 Mbit/s bus. A step that travels in one frame or
 * packet (CAN FD, serial) is never older than that frame. */
#define PARTS_MAX_AGE_TICKS UPRISE_TIMEOUT_TICKS
/* A COMMIT is fresh when its seq is 1..SEQ_WINDOW ahead of the last one (mod 2^16): up to
 * 15 lost steps in a row are tolerated; a repeat, an older or a far-jumping seq is a replay
 * or a foreign sender and is ignored. cmd = RESET (the harness's first step) resynchronises. */
#define SEQ_WINDOW 16u
/* End-to-end protection (docs/protocol.md): every request frame with an E2E header is
 * checked before anything in it is used; a wrong data ID, a wrong CRC, a repeated or
 * out-of-window counter each reject the frame (and any pending parts) with their own fault
 * code and counter. cmd = RESET (checked by the CRC) resynchronises the counter, as it
 * does the seq. */

typedef struct {
    uprise_law_in_t in;       /* parts received since the last COMMIT */
    uint8_t parts;            /* PART_* bitmask */
    uint8_t latched;          /* FALL / ENVELOPE / OVERFLOW / WATCHDOG / HARDFAULT, or NONE */
    uint8_t transient;        /* BAD_FRAME / INCOMPLETE / TIMEOUT, or NONE */
    uint8_t reported;         /* fault code last announced by STATUS */
    uint8_t had_step;         /* a valid complete step has run (mode leaves IDLE) */
    uint8_t seq_valid;        /* last_seq holds a fresh COMMIT's seq (not at boot) */
    uint32_t parts_age;       /* ticks since the first pending part arrived */
    uint16_t last_seq;
    uint16_t rx_frames;
    uint16_t bad_frames;
    uint16_t crc_errors;      /* E2E rejections by class (STATUS_E2E) */
    uint8_t data_id_errors;
    uint8_t counter_errors;
    uint8_t ctr_valid_commit; /* a COMMIT / STATE_FD counter was accepted since boot */
    uint8_t ctr_valid_fd;
    uint8_t last_ctr_commit;
    uint8_t last_ctr_fd;
    uprise_compact_t cmp;     /* compact profile: odometry and held set-points (compact.h) */
    uint8_t ctr_valid_sense;  /* compact profile: per-message E2E counter windows */
    uint8_t ctr_valid_traj;
    uint8_t ctr_valid_slope;
    uint8_t ctr_valid_control;
    uint8_t last_ctr_sense;
    uint8_t last_ctr_traj;
    uint8_t last_ctr_slope;
    uint8_t last_ctr_control;
    uint8_t tx_ctr_status;    /* our own E2E counters */
    uint8_t tx_ctr_status_e2e;
    uint32_t ticks_since_commit;
    uint32_t status_ticks;
    int32_t tau_cmd;
} app_state_t;

static app_state_t g;
static const uprise_law_in_t no_input; /* all inputs 0 (static storage), whatever their number */

uint8_t app_fault(void)
{
    return (g.latched != UPRISE_FAULT_NONE) ? g.latched : g.transient;
}

int32_t app_torque_command(void)
{
    return (app_fault() != UPRISE_FAULT_NONE) ? 0 : g.tau_cmd;
}

static uint8_t app_mode(void)
{
    if (app_fault() != UPRISE_FAULT_NONE) {
        return (uint8_t)UPRISE_MODE_FAULT;
    }
    return (uint8_t)((g.had_step != 0u) ? UPRISE_MODE_RUN : UPRISE_MODE_IDLE);
}

static uint8_t next_ctr(uint8_t *c)
{
    *c = (uint8_t)((*c + 1u) % UPRISE_E2E_P11_COUNTER_MOD);
    return *c;
}

/* STATUS, then STATUS_E2E (the rejections by class). */
static void send_status(void)
{
    uint8_t d[UPRISE_FRAME_LEN];
    g.reported = app_fault();
    uprise_pack_status(d, 0u, 0u, g.reported, app_mode(), g.last_seq, g.bad_frames);
    uprise_e2e_protect_status(d, next_ctr(&g.tx_ctr_status));
    transport_send(UPRISE_ID_STATUS, d, (uint8_t)UPRISE_FRAME_LEN);
    uprise_pack_status_e2e(d, 0u, 0u, g.rx_frames, g.crc_errors, g.data_id_errors, g.counter_errors);
    uprise_e2e_protect_status_e2e(d, next_ctr(&g.tx_ctr_status_e2e));
    transport_send(UPRISE_ID_STATUS_E2E, d, (uint8_t)UPRISE_FRAME_LEN);
}

/* STATUS "whenever the fault code changes" (interfaces.md s.3). */
static void status_if_changed(void)
{
    if (app_fault() != g.reported) {
        send_status();
    }
}

/* A stateful law (UPRISE_LAW_STATEFUL: the disturbance observer) starts afresh after the safe
 * state: at boot, after every step answered with a fault, at TIMEOUT. The harness replays the
 * same rule (hil/runner.py). */
static void law_reset(void)
{
#ifdef UPRISE_LAW_STATEFUL
    uprise_law_reset();
#endif
}

static void latch(uint8_t fault)
{
    if (g.latched == UPRISE_FAULT_NONE) { /* keep the first cause: it is the one to debug */
        g.latched = fault;
    }
}

void app_init(uint8_t boot_fault)
{
    g.in = no_input;
    g.parts = 0u;
    g.latched = UPRISE_FAULT_NONE;
    g.transient = UPRISE_FAULT_NONE;
    g.reported = UPRISE_FAULT_NONE;
    g.had_step = 0u;
    g.seq_valid = 0u;
    g.parts_age = 0u;
    g.last_seq = 0u;
    g.rx_frames = 0u;
    g.bad_frames = 0u;
    g.crc_errors = 0u;
    g.data_id_errors = 0u;
    g.counter_errors = 0u;
    g.ctr_valid_commit = 0u;
    g.ctr_valid_fd = 0u;
    g.last_ctr_commit = 0u;
    g.last_ctr_fd = 0u;
    uprise_compact_reset(&g.cmp, UPRISE_CONTROL_HZ);
    g.ctr_valid_sense = 0u;
    g.ctr_valid_traj = 0u;
    g.ctr_valid_slope = 0u;
    g.ctr_valid_control = 0u;
    g.last_ctr_sense = 0u;
    g.last_ctr_traj = 0u;
    g.last_ctr_slope = 0u;
    g.last_ctr_control = 0u;
    g.tx_ctr_status = UPRISE_E2E_P11_COUNTER_MOD - 1u; /* the first one sent is 0 */
    g.tx_ctr_status_e2e = UPRISE_E2E_P11_COUNTER_MOD - 1u;
    g.ticks_since_commit = 0u;
    g.status_ticks = 0u;
    g.tau_cmd = 0;
    if (boot_fault == UPRISE_FAULT_WATCHDOG || boot_fault == UPRISE_FAULT_HARDFAULT) {
        latch(boot_fault);
    }
    law_reset();
    send_status(); /* announce boot (and any reset cause) at once */
}

/* Pending parts can never make a fresh step any more: forget them. */
static void drop_parts(void)
{
    g.parts = 0u;
    g.parts_age = 0u;
}

void app_on_bad_frame(void)
{
    g.bad_frames++;
    drop_parts(); /* a step split around a bad frame is not one the sender vouched for */
    /* Garbage after a timeout is still "no COMMIT": TIMEOUT stays the reported cause. */
    if (g.transient != UPRISE_FAULT_TIMEOUT) {
        g.transient = (uint8_t)UPRISE_FAULT_BAD_FRAME;
    }
    status_if_changed();
}

/* A request frame failed its E2E check (class = fault code E2E_*): ignored, parts dropped. */
static void reject_e2e(uint8_t fault)
{
    if (fault == UPRISE_FAULT_E2E_CRC) {
        g.crc_errors++;
    } else if (fault == UPRISE_FAULT_E2E_DATA_ID) {
        g.data_id_errors++;
    } else {
        g.counter_errors++;
    }
    g.bad_frames++;
    drop_parts();
    if (g.transient != UPRISE_FAULT_TIMEOUT) { /* as app_on_bad_frame: TIMEOUT stays the cause */
        g.transient = fault;
    }
    status_if_changed();
}

static uint8_t e2e_class(int check)
{
    return (uint8_t)((check == UPRISE_E2E_BAD_DATA_ID) ? UPRISE_FAULT_E2E_DATA_ID : UPRISE_FAULT_E2E_CRC);
}

/* The counter window: 1..max_delta ahead of the last accepted one, or a resync (RESET, boot). */
static int ctr_fresh(uint8_t ctr, uint8_t *last, uint8_t *valid, unsigned mod, unsigned max_delta,
                     uint8_t cmd)
{
    if (ctr >= mod) {
        return 0; /* P11 counter 15 is never sent */
    }
    if (cmd != UPRISE_CMD_RESET && *valid != 0u) {
        unsigned delta = uprise_e2e_delta(ctr, *last, mod);
        if (delta == 0u || delta > max_delta) {
            return 0;
        }
    }
    *last = ctr;
    *valid = 1u;
    return 1;
}

static int32_t abs_sat(int32_t v)
{
    if (v == INT32_MIN) {
        return INT32_MAX;
    }
    return (v < 0) ? -v : v;
}

static int seq_fresh(uint16_t seq, uint8_t cmd)
{
    if (cmd == UPRISE_CMD_RESET || g.seq_valid == 0u) {
        return 1;
    }
    uint16_t ahead = (uint16_t)(seq - g.last_seq);
    return ahead >= 1u && ahead <= SEQ_WINDOW;
}

/* A replayed or out-of-window COMMIT: no step, no reply; fault SEQUENCE until a fresh one. */
static void reject_seq(void)
{
    drop_parts();
    g.transient = (uint8_t)UPRISE_FAULT_SEQUENCE;
    g.tau_cmd = 0;
    status_if_changed();
}

/* parts_crc of COMMIT against the parts held (the group CRC of a full-precision step). */
static int parts_crc_ok(uint16_t parts_crc)
{
    uint8_t b[UPRISE_E2E_PARTS_LEN];
    uprise_pack_parts(b, g.in.x, g.in.xdot, g.in.theta, g.in.thetadot, g.in.x_d, g.in.xdot_d, g.in.xddot_d,
                      g.in.phi, g.in.phi_ahead);
    return uprise_parts_crc(b) == parts_crc;
}

/* group_ok: 0 when the parts fail COMMIT.parts_crc (fault E2E_CRC, no law, tau 0). ctr: the
 * request's E2E counter, echoed in TORQUE. compact: reply TORQUE_C, and the drive gets the
 * torque rounded as that reply reports it (the harness plays the motor with it). */
static void run_step(uint16_t seq, uint8_t cmd, uint8_t ctr, int group_ok, int compact)
{
    uint8_t d[UPRISE_FRAME_LEN];
    uprise_law_out_t out = {0, 0u};
    uint8_t flags = 0u;

    g.last_seq = seq;
    g.seq_valid = 1u;
    g.ticks_since_commit = 0u;
    if (g.parts != PARTS_ALL) {
        g.transient = (uint8_t)UPRISE_FAULT_INCOMPLETE;
    } else if (group_ok == 0) {
        g.crc_errors++;
        g.transient = (uint8_t)UPRISE_FAULT_E2E_CRC;
    } else {
        if (cmd == UPRISE_CMD_RESET) {
            g.latched = UPRISE_FAULT_NONE;
        }
        g.transient = UPRISE_FAULT_NONE;
        g.had_step = 1u;
        /* Run the law even when a fault latched: its flags still tell the harness what the
         * law saw; the torque is forced to zero below. */
        uprise_law_step(&g.in, &out);
        flags = (uint8_t)(out.flags & 0xFFu);
        if (abs_sat(g.in.theta) > (int32_t)UPRISE_THETA_FALL) {
            latch((uint8_t)UPRISE_FAULT_FALL);
        } else if ((out.flags & (UPRISE_FLAG_ENVELOPE | UPRISE_FLAG_REJECTED)) != 0u) {
            latch((uint8_t)UPRISE_FAULT_ENVELOPE);
        } else if ((out.flags & UPRISE_FLAG_OVERFLOW) != 0u) {
            latch((uint8_t)UPRISE_FAULT_OVERFLOW);
        }
    }
    drop_parts();
    uint8_t fault = app_fault();
    g.tau_cmd = (fault == UPRISE_FAULT_NONE) ? out.tau : 0;
    if (fault != UPRISE_FAULT_NONE) {
        law_reset();
    }
    if (compact != 0) {
        int16_t tau16 = uprise_compact_tau(g.tau_cmd);
        g.tau_cmd = (int32_t)tau16 * (int32_t)(1L << UPRISE_SHIFT_TORQUE_C_TAU);
        uprise_pack_torque_c(d, 0u, 0u, tau16, uprise_compact_status(fault, out.flags & 0xFFu));
        uprise_e2e_protect_torque_c(d, (uint8_t)(ctr % UPRISE_E2E_P11_COUNTER_MOD));
        transport_send(UPRISE_ID_TORQUE_C, d, (uint8_t)UPRISE_LEN_TORQUE_C);
    } else {
        uprise_pack_torque(d, 0u, 0u, flags, fault, g.tau_cmd);
        uprise_e2e_protect_torque(d, (uint8_t)(ctr % UPRISE_E2E_P11_COUNTER_MOD));
        transport_send(UPRISE_ID_TORQUE, d, (uint8_t)UPRISE_FRAME_LEN);
    }
    status_if_changed();
}

/* STATE_FD (CAN FD only): one frame = the five parts + COMMIT. Validated like the classic
 * path (length, cmd) and stricter on the reserved bytes (must be 0: a non-zero byte means a
 * sender with a newer layout). An invalid frame is ignored whole (BAD_FRAME), a
 * half-assembled classic step is left as it is. A valid STATE_FD while classic parts are
 * pending discards those parts (they can never complete a step now) and counts that as
 * one bad frame (STATUS.bad_frames, fault BAD_FRAME until this very step clears it); the
 * STATE_FD step itself then runs and replies TORQUE. */
static void on_state_fd(const uint8_t *data, uint8_t len)
{
    uint16_t seq = 0u;
    uint16_t crc = 0u;
    uint8_t cmd = 0u;
    uint8_t ctr = 0u;
    uprise_law_in_t in = no_input;

    if (len != UPRISE_LEN_STATE_FD) {
        app_on_bad_frame();
        return;
    }
    int chk = uprise_e2e_check_state_fd(data, &ctr);
    if (chk != UPRISE_E2E_OK) {
        reject_e2e(e2e_class(chk));
        return;
    }
    if (uprise_reserved_zero_state_fd(data) == 0) {
        app_on_bad_frame();
        return;
    }
    uprise_unpack_state_fd(data, &crc, &ctr, &in.x, &in.xdot, &in.theta, &in.thetadot, &in.x_d,
                           &in.xdot_d, &in.xddot_d, &in.phi, &seq, &cmd, &in.phi_ahead);
    if (cmd != UPRISE_CMD_RUN && cmd != UPRISE_CMD_RESET) {
        app_on_bad_frame();
        return;
    }
    if (ctr_fresh(ctr, &g.last_ctr_fd, &g.ctr_valid_fd, UPRISE_E2E_P05_COUNTER_MOD,
                  UPRISE_E2E_MAX_DELTA_P05, cmd) == 0) {
        reject_e2e((uint8_t)UPRISE_FAULT_E2E_COUNTER);
        return;
    }
    if (g.parts != 0u) {
        app_on_bad_frame(); /* drops them */
    }
    g.rx_frames++;
    if (seq_fresh(seq, cmd) == 0) {
        reject_seq();
        return;
    }
    g.in = in;
    g.parts = PARTS_ALL;
    run_step(seq, cmd, ctr, 1, 0);
}

/* Compact profile (docs/protocol.md, "Compact profile"). Each frame carries its own P11
 * header and is checked before use; each message has its own counter window. */
#if UPRISE_COMPACT
static int compact_e2e(int chk, const uint8_t *ctr, uint8_t *last, uint8_t *valid)
{
    if (chk != UPRISE_E2E_OK) {
        reject_e2e(e2e_class(chk));
        return 0;
    }
    if (ctr_fresh(*ctr, last, valid, UPRISE_E2E_P11_COUNTER_MOD, UPRISE_E2E_MAX_DELTA_P11,
                  (uint8_t)UPRISE_CMD_RUN) == 0) {
        reject_e2e((uint8_t)UPRISE_FAULT_E2E_COUNTER);
        return 0;
    }
    return 1;
}

/* CONTROL(RESET) arms the controller: latched faults cleared, every compact counter window
 * resynchronised, odometry restarted at x = 0 (robot at rest), set-points forgotten. */
static void on_control(const uint8_t *data)
{
    uint8_t crc = 0u;
    uint8_t hdr = 0u;
    uint8_t ctr = 0u;
    uint8_t cmd = 0u;
    int chk = uprise_e2e_check_control(data, &ctr);
    if (chk != UPRISE_E2E_OK) {
        reject_e2e(e2e_class(chk));
        return;
    }
    uprise_unpack_control(data, &crc, &hdr, &cmd);
    if (cmd != UPRISE_CMD_RESET || ctr >= UPRISE_E2E_P11_COUNTER_MOD) { /* 15 is never sent */
        app_on_bad_frame();
        return;
    }
    g.last_ctr_control = ctr; /* RESET resynchronises, as COMMIT's does */
    g.ctr_valid_control = 1u;
    g.rx_frames++;
    drop_parts();
    g.latched = UPRISE_FAULT_NONE;
    g.transient = UPRISE_FAULT_NONE;
    g.ctr_valid_sense = 0u;
    g.ctr_valid_traj = 0u;
    g.ctr_valid_slope = 0u;
    g.seq_valid = 0u;
    g.last_seq = 0u;
    g.tau_cmd = 0;
    uprise_compact_reset(&g.cmp, UPRISE_CONTROL_HZ);
    law_reset();
    status_if_changed();
}

static void on_ref_traj(const uint8_t *data)
{
    uint8_t crc = 0u;
    uint8_t hdr = 0u;
    uint8_t ctr = 0u;
    int32_t x_d = 0;
    int16_t xdot_d = 0;
    if (compact_e2e(uprise_e2e_check_ref_traj(data, &ctr), &ctr, &g.last_ctr_traj, &g.ctr_valid_traj) == 0) {
        return;
    }
    uprise_unpack_ref_traj(data, &crc, &hdr, &x_d, &xdot_d);
    g.rx_frames++;
    uprise_compact_traj(&g.cmp, x_d, xdot_d);
}

static void on_ref_slope(const uint8_t *data)
{
    uint8_t crc = 0u;
    uint8_t hdr = 0u;
    uint8_t ctr = 0u;
    int16_t xddot_d = 0;
    int16_t phi = 0;
    int16_t phi_ahead = 0;
    if (compact_e2e(uprise_e2e_check_ref_slope(data, &ctr), &ctr, &g.last_ctr_slope, &g.ctr_valid_slope) == 0) {
        return;
    }
    uprise_unpack_ref_slope(data, &crc, &hdr, &xddot_d, &phi, &phi_ahead);
    g.rx_frames++;
    uprise_compact_slope(&g.cmp, xddot_d, phi, phi_ahead);
}

/* SENSE: decode the sensors (odometry, velocity, held set-points) and run the step. The
 * counter's delta is the number of periods since the previous SENSE (1 unless frames were
 * lost); without a valid set-point the step is INCOMPLETE (tau 0). */
static void on_sense(const uint8_t *data)
{
    uint8_t crc = 0u;
    uint8_t hdr = 0u;
    uint8_t ctr = 0u;
    uint16_t enc = 0u;
    int16_t theta = 0;
    int16_t thetadot = 0;
    uprise_compact_in_t ci;
    int chk = uprise_e2e_check_sense(data, &ctr);
    uint8_t had = g.ctr_valid_sense;
    uint8_t prev = g.last_ctr_sense;
    if (compact_e2e(chk, &ctr, &g.last_ctr_sense, &g.ctr_valid_sense) == 0) {
        return;
    }
    unsigned d = (had != 0u) ? uprise_e2e_delta(ctr, prev, UPRISE_E2E_P11_COUNTER_MOD) : 1u;
    uprise_unpack_sense(data, &crc, &hdr, &enc, &theta, &thetadot);
    if (g.parts != 0u) {
        app_on_bad_frame(); /* classic parts pending: they can never complete a step now */
    }
    g.rx_frames++;
    int ok = uprise_compact_sense(&g.cmp, (uint32_t)d, enc, theta, thetadot, &ci);
    g.in.x = ci.x;
    g.in.xdot = ci.xdot;
    g.in.theta = ci.theta;
    g.in.thetadot = ci.thetadot;
    g.in.x_d = ci.x_d;
    g.in.xdot_d = ci.xdot_d;
    g.in.xddot_d = ci.xddot_d;
    g.in.phi = ci.phi;
    g.in.phi_ahead = ci.phi_ahead;
    g.parts = (ok != 0) ? PARTS_ALL : 0u;
    run_step((uint16_t)(g.last_seq + d), (uint8_t)UPRISE_CMD_RUN, ctr, 1, 1);
}
#endif

void app_on_frame(uint32_t id, const uint8_t *data, uint8_t len)
{
    if (id == UPRISE_ID_STATE_FD) {
        on_state_fd(data, len);
        return;
    }
#if UPRISE_COMPACT
    if (id == UPRISE_ID_CONTROL) {
        if (len != UPRISE_LEN_CONTROL) {
            app_on_bad_frame();
            return;
        }
        on_control(data);
        return;
    }
#endif
    if (len != UPRISE_FRAME_LEN) {
        app_on_bad_frame();
        return;
    }
    switch (id) {
    case UPRISE_ID_STATE_X:
        uprise_unpack_state_x(data, &g.in.x, &g.in.xdot);
        g.parts |= PART_STATE_X;
        break;
    case UPRISE_ID_STATE_TH:
        uprise_unpack_state_th(data, &g.in.theta, &g.in.thetadot);
        g.parts |= PART_STATE_TH;
        break;
    case UPRISE_ID_REF_X:
        uprise_unpack_ref_x(data, &g.in.x_d, &g.in.xdot_d);
        g.parts |= PART_REF_X;
        break;
    case UPRISE_ID_REF_A:
        uprise_unpack_ref_a(data, &g.in.xddot_d, &g.in.phi);
        g.parts |= PART_REF_A;
        break;
    case UPRISE_ID_REF_P:
        if (uprise_reserved_zero_ref_p(data) == 0) {
            app_on_bad_frame(); /* a sender with a newer layout: drops the pending parts */
            return;
        }
        uprise_unpack_ref_p(data, &g.in.phi_ahead);
        g.parts |= PART_REF_P;
        break;
    case UPRISE_ID_COMMIT: {
        uint16_t seq = 0u;
        uint16_t parts_crc = 0u;
        uint8_t cmd = 0u;
        uint8_t crc = 0u;
        uint8_t ctr = 0u;
        int chk = uprise_e2e_check_commit(data, &ctr);
        if (chk != UPRISE_E2E_OK) {
            reject_e2e(e2e_class(chk)); /* drops the parts it would have committed */
            return;
        }
        uprise_unpack_commit(data, &crc, &ctr, &seq, &cmd, &parts_crc);
        if (cmd != UPRISE_CMD_RUN && cmd != UPRISE_CMD_RESET) {
            app_on_bad_frame(); /* drops the parts it would have committed */
            return;
        }
        ctr = (uint8_t)(ctr & 0x0Fu);
        if (ctr_fresh(ctr, &g.last_ctr_commit, &g.ctr_valid_commit, UPRISE_E2E_P11_COUNTER_MOD,
                      UPRISE_E2E_MAX_DELTA_P11, cmd) == 0) {
            reject_e2e((uint8_t)UPRISE_FAULT_E2E_COUNTER);
            return;
        }
        g.rx_frames++;
        if (seq_fresh(seq, cmd) == 0) {
            reject_seq();
            return;
        }
        run_step(seq, cmd, ctr, (g.parts == PARTS_ALL) ? parts_crc_ok(parts_crc) : 1, 0);
        return;
    }
#if UPRISE_COMPACT
    case UPRISE_ID_SENSE:
        on_sense(data);
        return;
    case UPRISE_ID_REF_TRAJ:
        on_ref_traj(data);
        return;
    case UPRISE_ID_REF_SLOPE:
        on_ref_slope(data);
        return;
#endif
    default:
        app_on_bad_frame();
        return;
    }
    g.rx_frames++;
}


void app_on_tick(void)
{
    if (g.parts != 0u) { /* parts_age counts ticks since the first pending part arrived */
        g.parts_age++;
        if (g.parts_age >= PARTS_MAX_AGE_TICKS) {
            drop_parts(); /* too old to be completed into a fresh step */
        }
    }
    if (g.had_step != 0u && g.ticks_since_commit < UPRISE_TIMEOUT_TICKS) {
        g.ticks_since_commit++;
        if (g.ticks_since_commit >= UPRISE_TIMEOUT_TICKS) {
            /* No COMMIT in time: the drive gets zero torque now (app_torque_command()). */
            g.transient = (uint8_t)UPRISE_FAULT_TIMEOUT;
            g.tau_cmd = 0;
            drop_parts();
            law_reset();
        }
    }
    g.status_ticks++;
    if (g.status_ticks >= STATUS_PERIOD_TICKS) {
        g.status_ticks = 0u;
        send_status();
    } else {
        status_if_changed();
    }
}
