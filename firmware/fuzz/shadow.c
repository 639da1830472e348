#include "shadow.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "app.h"
#include "uprise_law.h"
#include "uprise_proto.h"
#include "compact.h"

void real_app_on_frame(uint32_t id, const uint8_t *data, uint8_t len);
void real_app_on_bad_frame(void);

unsigned shadow_torques, shadow_statuses, shadow_bad_frames;
void (*shadow_forward)(uint32_t id, const uint8_t *data, uint8_t len);
shadow_rec_t shadow_log[SHADOW_LOG_MAX];
size_t shadow_log_len;

static struct {
    uint8_t parts;         /* bit per part id received valid since the last COMMIT */
    int32_t in[9];         /* x xdot theta thetadot x_d xdot_d xddot_d phi phi_ahead */
    int latched;           /* a fault that only cmd = 1 clears */
    int in_step;           /* a COMMIT / STATE_FD is being handled */
    int step_ok;           /* ... and its step is valid and fresh */
    uint16_t step_seq;
    uint8_t step_ctr;      /* the request's E2E counter: TORQUE echoes it (mod 15) */
    /* E2E (docs/protocol.md): counters of the last accepted COMMIT / STATE_FD */
    int ctr_valid_commit, ctr_valid_fd;
    unsigned last_ctr_commit, last_ctr_fd;
    int last_ok;           /* the last step handled was valid */
    uint32_t ticks_since_ok;
    /* freshness (docs/firmware.md "Freshness"): the seq window and the age of pending parts */
    int seq_valid;
    uint16_t last_seq;
    int had_step;          /* a complete fresh step has run: TIMEOUT can fire */
    uint32_t ticks_since_commit;
    uint32_t parts_age;
    /* compact profile: the law inputs come from the on-board decoding (compact.h, proven
     * equal to the harness's by tests/test_compact.py); what this model states on its own is
     * when a SENSE may give torque: authentic, fresh, after CONTROL(RESET) and set-points */
    uprise_compact_t cmp;
    int ctr_valid_c[4];    /* SENSE, REF_TRAJ, REF_SLOPE, CONTROL */
    unsigned last_ctr_c[4];
    int compact_step;      /* the step being handled is a SENSE: the reply is TORQUE_C */
} m;

#define SEQ_WINDOW 16u

static void drop_parts(void)
{
    m.parts = 0;
    m.parts_age = 0;
}

/* The E2E counter of an authentic COMMIT / STATE_FD is fresh when RESET (or the first since
 * boot) or 1..max_delta ahead of the last accepted one; a fresh one is accepted. */
static int ctr_ok(unsigned ctr, int *valid, unsigned *last, unsigned mod, unsigned max_delta, uint8_t cmd)
{
    if (ctr >= mod) {
        return 0;
    }
    if (cmd != UPRISE_CMD_RESET && *valid) {
        unsigned d = (ctr + mod - *last) % mod;
        if (d == 0u || d > max_delta) {
            return 0;
        }
    }
    *valid = 1;
    *last = ctr;
    return 1;
}

/* COMMIT.parts_crc over the parts the model holds. */
static int parts_crc_ok(const uint8_t *commit)
{
    uint8_t b[36];
    for (int i = 0; i < 9; i++) {
        uint32_t u = (uint32_t)m.in[i];
        b[4 * i] = (uint8_t)u;
        b[4 * i + 1] = (uint8_t)(u >> 8);
        b[4 * i + 2] = (uint8_t)(u >> 16);
        b[4 * i + 3] = (uint8_t)(u >> 24);
    }
    return uprise_parts_crc(b) == (uint16_t)(commit[5] | (commit[6] << 8));
}

/* A COMMIT / STATE_FD is fresh when RESET or 1..SEQ_WINDOW ahead of the last fresh one. */
static int fresh(uint16_t seq, uint8_t cmd)
{
    if (cmd == UPRISE_CMD_RESET || !m.seq_valid) {
        return 1;
    }
    uint16_t ahead = (uint16_t)(seq - m.last_seq);
    return ahead >= 1u && ahead <= SEQ_WINDOW;
}

static void accept_seq(uint16_t seq)
{
    m.seq_valid = 1;
    m.last_seq = seq;
    m.ticks_since_commit = 0;
}

void shadow_fail(const char *what)
{
    fprintf(stderr, "SHADOW: %s\n", what);
    abort();
}

static int32_t get_i32(const uint8_t *d)
{
    return (int32_t)((uint32_t)d[0] | ((uint32_t)d[1] << 8) | ((uint32_t)d[2] << 16) | ((uint32_t)d[3] << 24));
}

static int64_t mag(int32_t v) { return v < 0 ? -(int64_t)v : (int64_t)v; }

/* The envelope as the configuration states it (docs/fixed-point.md), not as the law codes it. */
static int in_envelope(const int32_t *v)
{
    static const int64_t env[9] = {UPRISE_ENV_X, UPRISE_ENV_XDOT, UPRISE_ENV_THETA, UPRISE_ENV_THETADOT,
                                   UPRISE_ENV_X_D, UPRISE_ENV_XDOT_D, UPRISE_ENV_XDDOT_D, UPRISE_ENV_PHI,
                                   UPRISE_ENV_PHI_AHEAD};
#ifdef UPRISE_LAW_PREVIEW
    const int n_read = 9;
#else
    const int n_read = 8;      /* a law without preview ignores phi_ahead */
#endif
    for (int i = 0; i < n_read; i++) {
        if (v[i] == INT32_MIN || mag(v[i]) > env[i]) {
            return 0;
        }
    }
    int64_t e = (int64_t)v[0] - (int64_t)v[4];
    return (e < 0 ? -e : e) <= (int64_t)UPRISE_ENV_X_ERR;
}

/* One complete step with these inputs and cmd: does it entitle the app to a torque? */
static void begin_step(const int32_t *in, uint8_t cmd, uint16_t seq)
{
    if (cmd == UPRISE_CMD_RESET) {
        m.latched = 0;
    }
    int ok = in_envelope(in) && mag(in[2]) <= (int64_t)UPRISE_THETA_FALL;
    if (!ok) {
        m.latched = 1;
    }
    m.in_step = 1;
    m.step_ok = ok && !m.latched;
    m.step_seq = seq;
    m.had_step = 1;          /* a complete step: the app's TIMEOUT can fire from now on */
}

static void end_step(void)
{
    m.in_step = 0;
    m.last_ok = m.step_ok;
    if (m.step_ok) {
        m.ticks_since_ok = 0;
    }
}

/* The compact profile's frames: 1 if handled here. */
static int compact_frame(uint32_t id, const uint8_t *data, uint8_t len)
{
    uint8_t ctr = 0u;
    if (id == UPRISE_ID_CONTROL && len == 3u && uprise_e2e_check_control(data, &ctr) == UPRISE_E2E_OK
            && data[2] == UPRISE_CMD_RESET && ctr < 15u) {
        drop_parts();
        m.latched = 0;
        memset(m.ctr_valid_c, 0, sizeof m.ctr_valid_c);
        m.ctr_valid_c[3] = 1;
        m.last_ctr_c[3] = ctr;
        m.seq_valid = 0;
        m.last_seq = 0;
        uprise_compact_reset(&m.cmp, UPRISE_CONTROL_HZ);
        real_app_on_frame(id, data, len);
        return 1;
    }
    if (id == UPRISE_ID_REF_TRAJ && len == 8u && uprise_e2e_check_ref_traj(data, &ctr) == UPRISE_E2E_OK
            && ctr_ok(ctr, &m.ctr_valid_c[1], &m.last_ctr_c[1], 15u, UPRISE_E2E_MAX_DELTA_P11, 0u)) {
        uprise_compact_traj(&m.cmp, get_i32(data + 2), (int16_t)(uint16_t)(data[6] | (data[7] << 8)));
        real_app_on_frame(id, data, len);
        return 1;
    }
    if (id == UPRISE_ID_REF_SLOPE && len == 8u && uprise_e2e_check_ref_slope(data, &ctr) == UPRISE_E2E_OK
            && ctr_ok(ctr, &m.ctr_valid_c[2], &m.last_ctr_c[2], 15u, UPRISE_E2E_MAX_DELTA_P11, 0u)) {
        uprise_compact_slope(&m.cmp, (int16_t)(uint16_t)(data[2] | (data[3] << 8)),
                             (int16_t)(uint16_t)(data[4] | (data[5] << 8)),
                             (int16_t)(uint16_t)(data[6] | (data[7] << 8)));
        real_app_on_frame(id, data, len);
        return 1;
    }
    if (id == UPRISE_ID_SENSE && len == 8u && uprise_e2e_check_sense(data, &ctr) == UPRISE_E2E_OK) {
        int had = m.ctr_valid_c[0];
        unsigned prev = m.last_ctr_c[0];
        if (!ctr_ok(ctr, &m.ctr_valid_c[0], &m.last_ctr_c[0], 15u, UPRISE_E2E_MAX_DELTA_P11, 0u)) {
            return 0;                   /* rejected: a bad frame for the model too */
        }
        unsigned d = had ? (ctr + 15u - prev) % 15u : 1u;
        uprise_compact_in_t ci;
        int held = uprise_compact_sense(&m.cmp, d, (uint16_t)(data[2] | (data[3] << 8)),
                                        (int16_t)(uint16_t)(data[4] | (data[5] << 8)),
                                        (int16_t)(uint16_t)(data[6] | (data[7] << 8)), &ci);
        int32_t in[9] = {ci.x, ci.xdot, ci.theta, ci.thetadot, ci.x_d, ci.xdot_d, ci.xddot_d, ci.phi, ci.phi_ahead};
        drop_parts();
        uint16_t seq = (uint16_t)(m.last_seq + d);
        accept_seq(seq);
        m.step_ctr = ctr;
        m.compact_step = 1;
        if (held) {
            begin_step(in, 0u, seq);
        } else {                        /* no valid set-point: INCOMPLETE, nothing latched */
            m.in_step = 1;
            m.step_ok = 0;
            m.step_seq = seq;
        }
        real_app_on_frame(id, data, len);
        end_step();
        m.compact_step = 0;
        return 1;
    }
    return 0;
}

void app_on_bad_frame(void)
{
    shadow_bad_frames++;
    drop_parts();
    real_app_on_bad_frame();
}

void app_on_frame(uint32_t id, const uint8_t *data, uint8_t len)
{
    if (shadow_log_len < SHADOW_LOG_MAX) {
        shadow_rec_t *r = &shadow_log[shadow_log_len++];
        r->id = id;
        r->len = len;
        memcpy(r->data, data, len > 64u ? 64u : len);
    }
    int part = -1;
    switch (id) {
    case UPRISE_ID_STATE_X: part = 0; break;
    case UPRISE_ID_STATE_TH: part = 1; break;
    case UPRISE_ID_REF_X: part = 2; break;
    case UPRISE_ID_REF_A: part = 3; break;
    case UPRISE_ID_REF_P: part = 4; break;
    default: break;
    }
    /* REF_P carries one input and reserved bytes 4-7 that must be 0 (else a bad frame) */
    if (part >= 0 && len == 8u && (part < 4 || (data[4] | data[5] | data[6] | data[7]) == 0u)) {
        if (m.parts == 0) {
            m.parts_age = 0;
        }
        m.parts |= (uint8_t)(1u << part);
        m.in[2 * part] = get_i32(data);
        if (part < 4) {
            m.in[2 * part + 1] = get_i32(data + 4);
        }
        real_app_on_frame(id, data, len);
        return;
    }
    uint8_t ctr = 0u;
    if (id == UPRISE_ID_COMMIT && len == 8u && uprise_e2e_check_commit(data, &ctr) == UPRISE_E2E_OK
            && data[4] <= 1u && ctr_ok(ctr, &m.ctr_valid_commit, &m.last_ctr_commit, 15u,
                                       UPRISE_E2E_MAX_DELTA_P11, data[4])) {
        uint16_t seq = (uint16_t)(data[2] | (data[3] << 8));
        if (!fresh(seq, data[4])) {  /* a replay: no step at all, its parts are gone */
            drop_parts();
            real_app_on_frame(id, data, len);
            return;
        }
        accept_seq(seq);
        m.step_ctr = ctr;
        if (m.parts == 0x1Fu && parts_crc_ok(data)) {
            begin_step(m.in, data[4], seq);
        } else {              /* INCOMPLETE or parts != parts_crc: no torque, nothing latched or cleared */
            m.in_step = 1;
            m.step_ok = 0;
            m.step_seq = seq;
        }
        drop_parts();
        real_app_on_frame(id, data, len);
        end_step();
        return;
    }
    if (id == UPRISE_ID_STATE_FD && len == 48u && uprise_e2e_check_state_fd(data, &ctr) == UPRISE_E2E_OK) {
        int zero = 1;
        for (unsigned i = 42u; i < 48u; i++) {
            zero &= data[i] == 0u;
        }
        if (zero && data[37] <= 1u && ctr_ok(ctr, &m.ctr_valid_fd, &m.last_ctr_fd, 256u,
                                             UPRISE_E2E_MAX_DELTA_P05, data[37])) {
            int32_t in[9];
            for (int i = 0; i < 8; i++) {
                in[i] = get_i32(data + 3 + 4 * i);
            }
            in[8] = get_i32(data + 38);   /* phi_ahead, after seq and cmd */
            uint16_t seq = (uint16_t)(data[35] | (data[36] << 8));
            drop_parts();
            if (!fresh(seq, data[37])) {
                real_app_on_frame(id, data, len);
                return;
            }
            accept_seq(seq);
            m.step_ctr = (uint8_t)(ctr % 15u);
            begin_step(in, data[37], seq);
            real_app_on_frame(id, data, len);
            end_step();
            return;
        }
    }
    if (compact_frame(id, data, len)) {
        return;
    }
    drop_parts();                       /* anything else is a bad frame: the parts are gone */
    real_app_on_frame(id, data, len);   /* ... and it must change nothing else torque-wise */
}

void transport_send(uint32_t id, const uint8_t *data, uint8_t len)
{
    uint8_t ctr = 0u;
    if (id == UPRISE_ID_TORQUE_C) {
        if (len != UPRISE_LEN_TORQUE_C || uprise_e2e_check_torque_c(data, &ctr) != UPRISE_E2E_OK) {
            shadow_fail("a TORQUE_C of the wrong length or without a valid E2E header");
        }
        shadow_torques++;
        int32_t tau = (int32_t)(int16_t)(uint16_t)(data[2] | (data[3] << 8)) * (int32_t)(1L << UPRISE_SHIFT_TORQUE_C_TAU);
        uint8_t fault = (uint8_t)(data[4] & 0x0Fu);
        if (mag(tau) > (int64_t)UPRISE_TAU_LIMIT) {
            shadow_fail("S2: |tau| beyond UPRISE_TAU_LIMIT (TORQUE_C)");
        }
        if (fault != 0u && tau != 0) {
            shadow_fail("S2: non-zero tau with a fault (TORQUE_C)");
        }
        if (!m.in_step || !m.compact_step) {
            shadow_fail("S1: TORQUE_C outside the handling of a SENSE");
        }
        if (ctr != m.step_ctr) {
            shadow_fail("S1: TORQUE_C does not echo the SENSE's E2E counter");
        }
        if (tau != 0 && !m.step_ok) {
            shadow_fail("S1: non-zero torque without a valid, fresh SENSE step");
        }
        if (shadow_forward != 0) {
            shadow_forward(id, data, len);
        }
        return;
    }
    if (len != 8u) {
        shadow_fail("reply of a length other than 8");
    }
    if ((id == UPRISE_ID_TORQUE && uprise_e2e_check_torque(data, &ctr) != UPRISE_E2E_OK)
            || (id == UPRISE_ID_STATUS && uprise_e2e_check_status(data, &ctr) != UPRISE_E2E_OK)
            || (id == UPRISE_ID_STATUS_E2E && uprise_e2e_check_status_e2e(data, &ctr) != UPRISE_E2E_OK)) {
        shadow_fail("a reply without a valid E2E header");
    }
    if (id == UPRISE_ID_TORQUE) {
        shadow_torques++;
        uint8_t fault = data[3];
        int32_t tau = get_i32(data + 4);
        if (mag(tau) > (int64_t)UPRISE_TAU_LIMIT) {
            shadow_fail("S2: |tau| beyond UPRISE_TAU_LIMIT");
        }
        if (fault != 0u && tau != 0) {
            shadow_fail("S2: non-zero tau with a fault");
        }
        if (!m.in_step || m.compact_step) {
            shadow_fail("S1: TORQUE outside the handling of a COMMIT");
        }
        if (ctr != m.step_ctr) {
            shadow_fail("S1: TORQUE does not echo the request's E2E counter");
        }
        if (tau != 0 && !m.step_ok) {
            shadow_fail("S1: non-zero torque without a valid, fresh step");
        }
    } else if (id == UPRISE_ID_STATUS || id == UPRISE_ID_STATUS_E2E) {
        shadow_statuses++;
    } else {
        shadow_fail("reply with an unknown id");
    }
    if (shadow_forward != 0) {
        shadow_forward(id, data, len);
    }
}

void shadow_tick(void)
{
    if (m.parts != 0) {        /* parts as old as the timeout are dropped */
        m.parts_age++;
        if (m.parts_age >= UPRISE_TIMEOUT_TICKS) {
            drop_parts();
        }
    }
    if (m.had_step && m.ticks_since_commit < UPRISE_TIMEOUT_TICKS) {
        m.ticks_since_commit++;
        if (m.ticks_since_commit >= UPRISE_TIMEOUT_TICKS) {
            drop_parts();      /* TIMEOUT */
        }
    }
    app_on_tick();
    if (m.ticks_since_ok < 0xFFFFFFFFu) {
        m.ticks_since_ok++;
    }
    int32_t cmd = app_torque_command();
    if (cmd != 0 && !m.last_ok) {
        shadow_fail("S3: drive torque without a valid last step");
    }
    if (cmd != 0 && m.ticks_since_ok >= UPRISE_TIMEOUT_TICKS) {
        shadow_fail("S3: drive torque after TIMEOUT ticks without a valid step");
    }
    if (mag(cmd) > (int64_t)UPRISE_TAU_LIMIT) {
        shadow_fail("S2: drive torque beyond the limit");
    }
}

void shadow_reset(void)
{
    memset(&m, 0, sizeof m);
    m.ticks_since_ok = 0xFFFFFFFFu;
    uprise_compact_reset(&m.cmp, UPRISE_CONTROL_HZ);
    shadow_torques = shadow_statuses = shadow_bad_frames = 0u;
    shadow_log_len = 0u;
    app_init(0u);
}
