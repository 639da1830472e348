/* The HIL engine: the closed loop of `hil run` in compiled code (docs/hil.md, "Engine").
 *
 * Each step: observe the plant, quantise, send the step's frames on the link's fd, wait for
 * TORQUE(seq), hold the torque on the plant for one period (RK4, plant.h generated from the
 * same model and parameters as host/model.py), record everything into the caller's
 * preallocated trace. Nothing is allocated and nothing is checked here: Python analyses the
 * trace after the run (float reference, bit-exact cffi law, faults). Real time paces steps
 * on CLOCK_MONOTONIC with absolute sleeps; a period the loop could not start in is counted
 * once and the schedule moves on (no catch-up burst).
 *
 * Not re-entrant: one run at a time per process (the serial decoder's upcalls below reach
 * the run through g_run). */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <poll.h>
#include <sched.h>
#include <stdint.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>

#include <linux/can.h>

#include "engine_api.h"
#include "plant.h"
#include "serlink.h"
#include "uprise_proto.h"
#include "compact.h"

#define MAX_REQ 6   /* the five parts and COMMIT (hil.codec.REQUEST_MESSAGES) */
/* eng_run_t.q holds the inputs' formats and tau's (engine_api.h): the contract's size. */
typedef char eng_q_fits[(sizeof ((eng_run_t *)0)->q / sizeof(int32_t) == IN_N + 1) ? 1 : -1];

static eng_run_t *g_run;        /* the run the serial decoder's upcalls report to */
static serlink_t g_ser;         /* harness-side decoder state (its tx side is unused) */
static int g_reply_seq = -1;    /* E2E counter the awaited TORQUE echoes, -1: none */
static int g_expect_ctr = -1;   /* the counter of the step's request (send_step) */
static uint8_t g_ctr_commit;    /* E2E sender counters (hil.codec.Codec.next_counter) */
static uint8_t g_ctr_fd;
static int g_st_last[2];        /* E2E receiver state of STATUS, STATUS_E2E (-1: none yet) */
static int g_is_socket;
static int g_synced;            /* serial: a good packet has been decoded */         /* serial over TCP (QEMU): read() == 0 is EOF, not "no data" */
static int g_got;               /* TORQUE(g_reply_seq) arrived */
static uint8_t g_flags, g_fault;
static int32_t g_tau;
/* compact profile (hil/compact.py Sender, the same policy and arithmetic) */
static uprise_compact_t g_dec;  /* the device's decoding, replayed on what we send */
static uint8_t g_ctr_c[4];      /* SENSE, REF_TRAJ, REF_SLOPE, CONTROL sender counters */
static int32_t g_age_traj, g_age_slope;
static int g_held_valid;
static int16_t g_held_a, g_held_p, g_held_pa;
/* phi ahead of the robot, when the contract has it (a law with the slope preview) */
#ifdef SIG_PHI_AHEAD
#define COMPACT_PHI_AHEAD(in) ((in)[SIG_PHI_AHEAD])
#else
#define COMPACT_PHI_AHEAD(in) ((in)[SIG_PHI])
#endif

double eng_now(void)
{
    struct timespec ts;
    (void)clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* host.signals.quantize_one: round half away from zero, saturate to +-INT32_MAX (INT32_MIN
 * is the law's "no value", never the image of a number; NaN never gets here). */
int32_t eng_quantise(double phys, int32_t q)
{
    double v = phys * (double)(1LL << q);
    if (v >= 2147483647.0) {
        return INT32_MAX;
    }
    if (v <= -2147483647.0) {
        return -INT32_MAX;
    }
    double a = floor(fabs(v) + 0.5);
    return (int32_t)(v >= 0 ? a : -a);
}

double eng_phi(double x, const double *ends, const double *slopes, int32_t n_seg)
{
    return plant_phi(x, ends, slopes, n_seg);
}

/* host.sim.ClosedLoop.advance: the torque held over the period, disturbance per substep. */
void eng_plant_step(double *state, double tau, const double *dist_sub, int substeps, double h,
                    const double *ends, const double *slopes, int32_t n_seg)
{
    for (int j = 0; j < substeps; j++) {
        plant_rk4(state, tau + dist_sub[j], h, ends, slopes, n_seg);
    }
}

static void event(eng_run_t *r, int32_t kind, int32_t a, int32_t b)
{
    if (r->events_n < r->events_cap) {
        eng_event_t *e = &r->events[r->events_n];
        e->step = r->k;
        e->kind = kind;
        e->a = a;
        e->b = b;
        e->t = eng_now() - r->t0;
    }
    r->events_n++;
}

static void log_frame(eng_run_t *r, uint32_t id, const uint8_t *data, uint8_t len, int rx, double t)
{
    if (r->frames == NULL) {
        return;
    }
    if (r->frames_n < r->frames_cap) {
        eng_frame_t *f = &r->frames[r->frames_n];
        f->t = t - r->t0;
        f->id = id;
        f->len = len;
        f->rx = (uint8_t)rx;
        memcpy(f->data, data, len <= 64u ? len : 64u);
    }
    r->frames_n++;
}

/* hil.codec.E2EReceiver: 1..max_delta ahead of the last accepted counter (the first: any). */
static int status_fresh(int which, uint8_t ctr)
{
    if (ctr >= UPRISE_E2E_P11_COUNTER_MOD) {
        return 0;
    }
    if (g_st_last[which] >= 0) {
        unsigned delta = uprise_e2e_delta(ctr, (unsigned)g_st_last[which], UPRISE_E2E_P11_COUNTER_MOD);
        if (delta == 0u) {
            return 0;
        }
        if (delta > UPRISE_E2E_MAX_DELTA_P11) {
            g_st_last[which] = ctr; /* a jump is reported once (AUTOSAR P11 stores the counter) */
            return 0;
        }
    }
    g_st_last[which] = ctr;
    return 1;
}

/* A STATUS with mode IDLE announces a (re)booted device: its counters restart (always 1). */
static int status_boot(const uint8_t *data)
{
    if (data[3] == UPRISE_MODE_IDLE) {
        g_st_last[0] = g_st_last[1] = -1;
    }
    return 1;
}

/* One frame from the device (CAN frame or serial record). A reply failing its E2E check
 * (data ID, CRC, STATUS counter) is a bad frame. */
static void on_reply(eng_run_t *r, uint32_t id, const uint8_t *data, uint8_t len)
{
    r->rx_frames++;
    log_frame(r, id, data, len, 1, eng_now());
    uint8_t ctr = 0u;
    if (id == UPRISE_ID_TORQUE && len == UPRISE_LEN_TORQUE
            && uprise_e2e_check_torque(data, &ctr) == UPRISE_E2E_OK) {
        uint8_t crc, ctr_byte, flags, fault;
        int32_t tau;
        uprise_unpack_torque(data, &crc, &ctr_byte, &flags, &fault, &tau);
        int32_t seq = ctr;
        if ((int)seq == g_reply_seq && !g_got) {
            g_got = 1;
            g_flags = flags;
            g_fault = fault;
            g_tau = tau;
        } else {
            r->stale++;
            event(r, EV_STALE_SEQ, seq, g_reply_seq);
        }
    } else if (id == UPRISE_ID_TORQUE_C && len == UPRISE_LEN_TORQUE_C
               && uprise_e2e_check_torque_c(data, &ctr) == UPRISE_E2E_OK) {
        uint8_t crc, ctr_byte, status;
        int16_t tau16;
        uprise_unpack_torque_c(data, &crc, &ctr_byte, &tau16, &status);
        if ((int)ctr == g_reply_seq && !g_got) { /* hil.compact.unfold_status */
            g_got = 1;
            g_fault = (uint8_t)(status & 0x0Fu);
            g_flags = (uint8_t)(((status & 0x10u) ? UPRISE_LAWFLAG_SATURATED : 0u)
                                | ((status & 0x20u) ? UPRISE_LAWFLAG_ENVELOPE : 0u)
                                | ((status & 0x40u) ? UPRISE_LAWFLAG_OVERFLOW : 0u)
                                | ((status & 0x80u) ? UPRISE_LAWFLAG_FRESH : 0u));
            g_tau = (int32_t)tau16 * (int32_t)(1L << UPRISE_SHIFT_TORQUE_C_TAU);
        } else {
            r->stale++;
            event(r, EV_STALE_SEQ, ctr, g_reply_seq);
        }
    } else if (id == UPRISE_ID_STATUS && len == UPRISE_LEN_STATUS
               && uprise_e2e_check_status(data, &ctr) == UPRISE_E2E_OK && status_boot(data)
               && status_fresh(0, ctr)) {
        uint8_t crc, ctr_byte, fault, mode;
        uint16_t last_seq, bad;
        uprise_unpack_status(data, &crc, &ctr_byte, &fault, &mode, &last_seq, &bad);
        r->status_frames++;
        event(r, EV_STATUS, (int32_t)fault | ((int32_t)mode << 8), last_seq);
    } else if (id == UPRISE_ID_STATUS_E2E && len == UPRISE_LEN_STATUS_E2E
               && uprise_e2e_check_status_e2e(data, &ctr) == UPRISE_E2E_OK && status_fresh(1, ctr)) {
        /* the counts by class: in the log; the firmware tests read them */
    } else {
        r->bad_frames++;
        event(r, EV_BAD_FRAME, (int32_t)id, len);
    }
}

/* serlink's upcalls (firmware/common/serlink.c), here on the harness side of the link. */
void app_on_frame(uint32_t id, const uint8_t *data, uint8_t len)
{
    g_synced = 1;
    on_reply(g_run, id, data, len);
}

void app_on_bad_frame(void)
{
    if (!g_synced) { /* the stream was opened in the middle of a packet: resynchronising */
        g_run->resync_packets++;
        return;
    }
    g_run->bad_packets++;
    event(g_run, EV_BAD_PACKET, 0, 0);
}

/* Write all of buf; EAGAIN/ENOBUFS wait briefly (bounded by the reply timeout). */
static int write_all(eng_run_t *r, const void *buf, size_t len)
{
    const uint8_t *p = buf;
    size_t done = 0u;
    double give_up = eng_now() + r->reply_timeout;
    while (done < len) {
        ssize_t n = write(r->fd, p + done, len - done);
        if (n > 0) {
            done += (size_t)n;
            continue;
        }
        if (n < 0 && errno == EINTR) {
            continue;
        }
        if (n < 0 && errno != EAGAIN && errno != ENOBUFS) {
            r->abort_errno = errno;
            return -1;
        }
        r->tx_short++;
        if (eng_now() > give_up) {
            r->abort_errno = ETIMEDOUT;
            return -1;
        }
        struct pollfd pf = {r->fd, POLLOUT, 0};
        if (errno == ENOBUFS || poll(&pf, 1, 1) == 0) { /* vcan: queue full, no POLLOUT edge */
            struct timespec ts = {0, 200000};
            (void)nanosleep(&ts, NULL);
        }
    }
    return 0;
}

static void put_record(uint8_t *payload, size_t *off, uint32_t id, const uint8_t *d, uint8_t len)
{
    payload[(*off)++] = (uint8_t)(id & 0xFFu);
    payload[(*off)++] = (uint8_t)(id >> 8);
    payload[(*off)++] = len;
    memcpy(payload + *off, d, len);
    *off += len;
}

/* One step's classic frames: logged, then one write each on CAN or one packet on serial. */
static int send_frames(eng_run_t *r, const uint32_t *ids, uint8_t (*d)[UPRISE_FRAME_LEN], const uint8_t *lens,
                       int n, double t)
{
    for (int i = 0; i < n; i++) {
        log_frame(r, ids[i], d[i], lens[i], 0, t);
    }
    r->tx_frames += n;
    if (r->link == ENG_LINK_CAN) {
        for (int i = 0; i < n; i++) {
            struct can_frame f;
            memset(&f, 0, sizeof f);
            f.can_id = ids[i];
            f.can_dlc = lens[i];
            memcpy(f.data, d[i], lens[i]);
            if (write_all(r, &f, CAN_MTU) != 0) {
                return -1;
            }
        }
        return 0;
    }
    uint8_t payload[SERLINK_MAX_PAYLOAD];
    uint8_t wire[SERLINK_MAX_WIRE];
    size_t off = 0u;
    for (int i = 0; i < n; i++) {
        put_record(payload, &off, ids[i], d[i], lens[i]);
    }
    size_t w = serlink_encode(payload, off, wire, sizeof wire);
    return write_all(r, wire, w);
}

/* The step's request, in hil.codec.Codec.request_frames order. */
static int send_step(eng_run_t *r, const int32_t *raw, uint16_t seq, uint8_t cmd)
{
    static const uint32_t ids[MAX_REQ] = {UPRISE_ID_STATE_X, UPRISE_ID_STATE_TH, UPRISE_ID_REF_X,
                                          UPRISE_ID_REF_A, UPRISE_ID_REF_P, UPRISE_ID_COMMIT};
    uint8_t d[MAX_REQ][UPRISE_FRAME_LEN];
    double t = eng_now();
    if (r->link == ENG_LINK_CANFD) {
        struct canfd_frame f;
        memset(&f, 0, sizeof f);
        f.can_id = UPRISE_ID_STATE_FD;
        f.len = UPRISE_LEN_STATE_FD;
        f.flags = CANFD_BRS;
        uprise_pack_state_fd(f.data, 0u, 0u, raw[SIG_X], raw[SIG_XDOT], raw[SIG_THETA], raw[SIG_THETADOT],
                             raw[SIG_X_D], raw[SIG_XDOT_D], raw[SIG_XDDOT_D], raw[SIG_PHI], seq, cmd,
                             raw[SIG_PHI_AHEAD]);
        g_ctr_fd = (uint8_t)(g_ctr_fd + 1u);
        uprise_e2e_protect_state_fd(f.data, g_ctr_fd);
        g_expect_ctr = g_reply_seq = (int)(g_ctr_fd % UPRISE_E2E_P11_COUNTER_MOD);
        log_frame(r, f.can_id, f.data, f.len, 0, t);
        r->tx_frames++;
        return write_all(r, &f, CANFD_MTU);
    }
    uprise_pack_state_x(d[0], raw[SIG_X], raw[SIG_XDOT]);
    uprise_pack_state_th(d[1], raw[SIG_THETA], raw[SIG_THETADOT]);
    uprise_pack_ref_x(d[2], raw[SIG_X_D], raw[SIG_XDOT_D]);
    uprise_pack_ref_a(d[3], raw[SIG_XDDOT_D], raw[SIG_PHI]);
    uprise_pack_ref_p(d[4], raw[SIG_PHI_AHEAD]);
    uint8_t parts[UPRISE_E2E_PARTS_LEN];
    uprise_pack_parts(parts, raw[SIG_X], raw[SIG_XDOT], raw[SIG_THETA], raw[SIG_THETADOT], raw[SIG_X_D],
                      raw[SIG_XDOT_D], raw[SIG_XDDOT_D], raw[SIG_PHI], raw[SIG_PHI_AHEAD]);
    uprise_pack_commit(d[5], 0u, 0u, seq, cmd, uprise_parts_crc(parts));
    g_ctr_commit = (uint8_t)((g_ctr_commit + 1u) % UPRISE_E2E_P11_COUNTER_MOD);
    uprise_e2e_protect_commit(d[5], g_ctr_commit);
    g_expect_ctr = g_reply_seq = g_ctr_commit;
    static const uint8_t lens[MAX_REQ] = {UPRISE_FRAME_LEN, UPRISE_FRAME_LEN, UPRISE_FRAME_LEN,
                                          UPRISE_FRAME_LEN, UPRISE_FRAME_LEN, UPRISE_FRAME_LEN};
    return send_frames(r, ids, d, lens, MAX_REQ, t); /* 6 x 11 bytes: one serial packet */
}

static int16_t sat16q(double v, int q)
{
    int32_t r = eng_quantise(v, q);
    return (int16_t)(r > 32767 ? 32767 : (r < -32767 ? -32767 : r));
}

static uint8_t next_c(int i)
{
    g_ctr_c[i] = (uint8_t)((g_ctr_c[i] + 1u) % UPRISE_E2E_P11_COUNTER_MOD);
    return g_ctr_c[i];
}

/* hil.compact.Sender.step: this period's frames (CONTROL at step 0, REF_SLOPE and REF_TRAJ
 * when needed, SENSE last), and in raw the law inputs the device decodes from them. */
static int send_compact(eng_run_t *r, const double *in, int32_t *raw, int64_t k)
{
    uint32_t ids[4];
    uint8_t d[4][UPRISE_FRAME_LEN];
    uint8_t lens[4];
    int n = 0;
    double t = eng_now();
    if (k == 0) {
        uprise_compact_reset(&g_dec, (uint32_t)r->control_hz);
        g_held_valid = 0;
        g_age_traj = g_age_slope = r->keepalive;
        uprise_pack_control(d[n], 0u, 0u, (uint8_t)UPRISE_CMD_RESET);
        uprise_e2e_protect_control(d[n], next_c(3));
        ids[n] = UPRISE_ID_CONTROL;
        lens[n++] = (uint8_t)UPRISE_LEN_CONTROL;
    }
    int16_t a16 = sat16q(in[SIG_XDDOT_D], UPRISE_Q_REF_SLOPE_XDDOT_D);
    int16_t p16 = sat16q(in[SIG_PHI], UPRISE_Q_REF_SLOPE_PHI);
    int16_t pa16 = sat16q(COMPACT_PHI_AHEAD(in), UPRISE_Q_REF_SLOPE_PHI_AHEAD);
    if (!g_held_valid || g_held_p != p16 || g_held_pa != pa16 || g_age_slope >= r->keepalive
            || fabs((double)g_held_a - (double)a16) > r->thr_a * ldexp(1.0, UPRISE_Q_REF_SLOPE_XDDOT_D)) {
        uprise_pack_ref_slope(d[n], 0u, 0u, a16, p16, pa16);
        uprise_e2e_protect_ref_slope(d[n], next_c(2));
        ids[n] = UPRISE_ID_REF_SLOPE;
        lens[n++] = (uint8_t)UPRISE_FRAME_LEN;
        uprise_compact_slope(&g_dec, a16, p16, pa16);
        g_held_valid = 1;
        g_held_a = a16;
        g_held_p = p16;
        g_held_pa = pa16;
        g_age_slope = 0;
        r->ref_frames++;
    }
    int32_t xq = eng_quantise(in[SIG_X_D] - r->x_origin, r->q[SIG_X_D]);
    int32_t vq = eng_quantise(in[SIG_XDOT_D], r->q[SIG_XDOT_D]);
    int32_t ex = 0;
    int32_t ev = 0;
    uprise__compact_ref(&g_dec, &ex, &ev);
    if (!g_dec.have_traj || g_age_traj >= r->keepalive
            || fabs((double)ex - (double)xq) > r->thr_x * ldexp(1.0, r->q[SIG_X_D])
            || fabs((double)ev - (double)vq) > r->thr_v * ldexp(1.0, r->q[SIG_XDOT_D])) {
        int16_t v16 = sat16q(in[SIG_XDOT_D], UPRISE_Q_REF_TRAJ_XDOT_D);
        uprise_pack_ref_traj(d[n], 0u, 0u, xq, v16);
        uprise_e2e_protect_ref_traj(d[n], next_c(1));
        ids[n] = UPRISE_ID_REF_TRAJ;
        lens[n++] = (uint8_t)UPRISE_FRAME_LEN;
        uprise_compact_traj(&g_dec, xq, v16);
        g_age_traj = 0;
        r->ref_frames++;
    }
    uint16_t enc = (uint16_t)((uint32_t)eng_quantise(in[SIG_X] - r->x_origin, UPRISE_Q_SENSE_ENC) & 0xFFFFu);
    int16_t th16 = sat16q(in[SIG_THETA], UPRISE_Q_SENSE_THETA);
    int16_t thd16 = sat16q(in[SIG_THETADOT], UPRISE_Q_SENSE_THETADOT);
    uprise_pack_sense(d[n], 0u, 0u, enc, th16, thd16);
    uint8_t c = next_c(0);
    uprise_e2e_protect_sense(d[n], c);
    ids[n] = UPRISE_ID_SENSE;
    lens[n++] = (uint8_t)UPRISE_FRAME_LEN;
    uprise_compact_in_t ci;
    (void)uprise_compact_sense(&g_dec, 1u, enc, th16, thd16, &ci);
    raw[SIG_X] = ci.x;
    raw[SIG_XDOT] = ci.xdot;
    raw[SIG_THETA] = ci.theta;
    raw[SIG_THETADOT] = ci.thetadot;
    raw[SIG_X_D] = ci.x_d;
    raw[SIG_XDOT_D] = ci.xdot_d;
    raw[SIG_XDDOT_D] = ci.xddot_d;
    raw[SIG_PHI] = ci.phi;
#ifdef SIG_PHI_AHEAD
    raw[SIG_PHI_AHEAD] = ci.phi_ahead;
#endif
    g_age_traj++;
    g_age_slope++;
    g_expect_ctr = g_reply_seq = c;
    return send_frames(r, ids, d, lens, n, t); /* at most 6 + 3 x 11 bytes: one serial packet */
}

/* Read what is there without blocking; -1 when the link is gone. */
static int drain(eng_run_t *r)
{
    for (int batch = 0; batch < 64; batch++) { /* bounded; poll brings us back */
        if (r->link == ENG_LINK_SERIAL) {
            uint8_t buf[512];
            ssize_t n = read(r->fd, buf, sizeof buf);
            if (n == 0) {
                if (!g_is_socket) {
                    return 0; /* a raw tty (VMIN = VTIME = 0) with nothing to read */
                }
                r->abort_errno = -1;
                return -1; /* a socket at EOF: the device closed the connection */
            }
            if (n < 0) {
                if (errno == EAGAIN || errno == EINTR) {
                    return 0;
                }
                r->abort_errno = errno;
                return -1;
            }
            for (ssize_t i = 0; i < n; i++) {
                r->rx_packets += serlink_rx_byte(&g_ser, buf[i]);
            }
        } else {
            struct canfd_frame f;
            ssize_t n = recv(r->fd, &f, sizeof f, MSG_DONTWAIT);
            if (n < 0) {
                if (errno == EAGAIN || errno == EINTR) {
                    return 0;
                }
                r->abort_errno = errno;
                return -1;
            }
            if ((f.can_id & (CAN_ERR_FLAG | CAN_RTR_FLAG)) != 0u) {
                continue; /* error and remote frames carry no data for us (python-can alike) */
            }
            uint32_t id = f.can_id & ((f.can_id & CAN_EFF_FLAG) ? CAN_EFF_MASK : CAN_SFF_MASK);
            uint8_t len = (n == (ssize_t)CAN_MTU) ? ((struct can_frame *)&f)->can_dlc : f.len;
            if (len > 64u) {
                len = 64u;
            }
            on_reply(r, (f.can_id & CAN_EFF_FLAG) ? (id | 0x80000000u) : id, f.data, len);
        }
    }
    return 0;
}

/* Wait until TORQUE(seq) or `until`; 1 got, 0 timed out, -1 link lost, -2 interrupted. */
static int wait_reply(eng_run_t *r, double until)
{
    while (!g_got) {
        if (drain(r) != 0) {
            return -1;
        }
        if (g_got) {
            break;
        }
        double left = until - eng_now();
        if (left <= 0) {
            return 0;
        }
        struct timespec to = {(time_t)left, (long)((left - (double)(time_t)left) * 1e9)};
        struct pollfd pf[2] = {{r->fd, POLLIN, 0}, {r->wake_fd, POLLIN, 0}};
        int n = ppoll(pf, r->wake_fd >= 0 ? 2 : 1, &to, NULL);
        if (n < 0) {
            if (errno == EINTR) {
                return -2;
            }
            r->abort_errno = errno;
            return -1;
        }
        if (r->wake_fd >= 0 && (pf[1].revents & POLLIN) != 0) {
            return -2; /* a signal came while we were not in a system call: handle it now */
        }
        if (n > 0 && (pf[0].revents & POLLIN) == 0 && (pf[0].revents & (POLLHUP | POLLERR | POLLNVAL)) != 0) {
            r->abort_errno = -1;
            return -1; /* the device end closed (a pty whose master is gone) */
        }
    }
    return 1;
}

/* Sleep to t (absolute, CLOCK_MONOTONIC): coarse sleep, then spin the last r->spin s. */
static int sleep_until(eng_run_t *r, double t)
{
    double coarse = t - r->spin;
    if (coarse > eng_now()) {
        struct timespec ts = {(time_t)coarse, (long)((coarse - (double)(time_t)coarse) * 1e9)};
        int rc = clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
        if (rc == EINTR) {
            return -1;
        }
    }
    while (eng_now() < t) { /* bounded by r->spin */
    }
    return 0;
}

static int bad_args(const eng_run_t *r)
{
    return r->n_steps <= 0 || r->substeps <= 0 || !(r->dt > 0) || !(r->h > 0) || r->n_seg <= 0 ||
           !(r->reply_timeout > 0) || r->abort_after_silent <= 0 || r->fd < 0 || r->tr_state == NULL ||
           r->link < ENG_LINK_SERIAL || r->link > ENG_LINK_CANFD || r->k < 0 || r->k > r->n_steps ||
           (r->compact && (r->link == ENG_LINK_CANFD || r->control_hz <= 0 || r->control_hz > 10000 ||
                           r->keepalive <= 0 || UPRISE_COMPACT == 0));
}

int eng_run(eng_run_t *r)
{
    if (bad_args(r)) {
        r->abort_code = ENG_ABORT_BAD_ARGS;
        return ENG_ABORT;
    }
    for (int i = 0; i < 9; i++) {
        if (r->q[i] < 0 || r->q[i] > 31) {
            r->abort_code = ENG_ABORT_BAD_ARGS;
            return ENG_ABORT;
        }
    }
    g_run = r;
    if (!r->started) {
        struct stat sb;
        serlink_init(&g_ser, 0);
        g_synced = 0;
        g_ctr_commit = (uint8_t)(UPRISE_E2E_P11_COUNTER_MOD - 1u); /* the first frame sent has 0 */
        g_ctr_fd = 0xFFu;
        for (int i = 0; i < 4; i++) {
            g_ctr_c[i] = (uint8_t)(UPRISE_E2E_P11_COUNTER_MOD - 1u); /* the first frame of each has 0 */
        }
        g_st_last[0] = g_st_last[1] = -1;
        g_is_socket = fstat(r->fd, &sb) == 0 && S_ISSOCK(sb.st_mode);
        r->t0 = eng_now();
        r->anchor = r->t0;
        r->started = 1;
    }
    const double q_tau = ldexp(1.0, -r->q[IN_N]);
    for (; r->k < r->n_steps; r->k++) {
        const int64_t k = r->k;
        double *s = r->state;
        int32_t *raw = &r->tr_raw[k * IN_N];
        uint16_t seq = (uint16_t)((k + 1) & 0xFFFF);
        if (!r->waiting) {
            if (!(isfinite(s[0]) && isfinite(s[1]) && isfinite(s[2]) && isfinite(s[3]))) {
                r->abort_code = ENG_ABORT_NAN;
                return ENG_ABORT;
            }
            /* host.sim.ClosedLoop.observe */
            double *in = &r->tr_in[k * IN_N];
            in[SIG_X] = s[0];
            in[SIG_XDOT] = s[1];
            in[SIG_THETA] = s[2] + r->noise[k];   /* the measured tilt */
            in[SIG_THETADOT] = s[3];
            in[SIG_X_D] = r->ref[k * 3];
            in[SIG_XDOT_D] = r->ref[k * 3 + 1];
            in[SIG_XDDOT_D] = r->ref[k * 3 + 2];
            in[SIG_PHI] = plant_phi(s[0], r->ends, r->slopes, r->n_seg);
            in[SIG_PHI_AHEAD] = r->preview > 0 ? plant_phi(s[0] + r->preview * in[SIG_XDOT_D], r->ends, r->slopes,
                                                           r->n_seg)
                                               : in[SIG_PHI];
            if (!r->compact) {
                for (int i = 0; i < IN_N; i++) {
                    raw[i] = eng_quantise(in[i], r->q[i]);
                }
            }
            memcpy(&r->tr_state[k * 4], s, 4 * sizeof s[0]);
            double sched = eng_now();
            if (r->realtime) {
                sched = r->anchor + (double)k * r->dt;
                double now = eng_now();
                if (now >= sched + r->dt) { /* this step's whole period is gone */
                    int64_t lost = (int64_t)floor((now - sched) / r->dt);
                    r->anchor += (double)lost * r->dt;
                    sched += (double)lost * r->dt;
                    if (r->prev_late) {
                        r->missed_device += lost;
                    } else {
                        r->missed_loop += lost;
                    }
                    event(r, EV_OVERRUN, (int32_t)(lost > INT32_MAX ? INT32_MAX : lost), r->prev_late);
                }
                if (sleep_until(r, sched) != 0) {
                    return ENG_EINTR; /* nothing sent yet: the step restarts */
                }
            }
            r->tr_sched[k] = sched - r->t0;
            g_got = 0;
            r->cur_send = eng_now();
            int sent = r->compact ? send_compact(r, in, raw, k)
                                  : send_step(r, raw, seq, (uint8_t)(k == 0 ? r->first_cmd : 0));
            if (sent != 0) {
                r->abort_code = ENG_ABORT_LINK_LOST;
                return ENG_ABORT;
            }
            r->tr_send[k] = r->cur_send - r->t0;
            r->waiting = 1;
        }
        g_reply_seq = g_expect_ctr; /* again after an interrupted wait */
        int w = wait_reply(r, r->cur_send + r->reply_timeout);
        if (w == -2) {
            return ENG_EINTR; /* resumes waiting for this very step */
        }
        if (w == -1) {
            r->abort_code = ENG_ABORT_LINK_LOST;
            return ENG_ABORT;
        }
        r->waiting = 0;
        double tau = 0.0; /* no reply: what a device in TIMEOUT would do */
        r->tr_got[k] = (uint8_t)w;
        if (w == 1) {
            double t_rx = eng_now();
            r->tr_rx[k] = t_rx - r->t0;
            r->tr_tau[k] = g_tau;
            r->tr_flags[k] = g_flags;
            r->tr_fault[k] = g_fault;
            r->prev_late = (t_rx - r->cur_send) > r->deadline;
            r->silent = 0;
            tau = (double)g_tau * q_tau;
        } else {
            r->tr_rx[k] = NAN;
            r->tr_tau[k] = 0;
            r->tr_flags[k] = 0u;
            r->tr_fault[k] = 0u;
            r->prev_late = 1;
            r->no_reply++;
            r->silent++;
            event(r, EV_NO_REPLY, seq, 0);
        }
        g_reply_seq = -1;
        if (r->torque_limit > 0) {
            tau = tau < -r->torque_limit ? -r->torque_limit : tau;
            tau = tau > r->torque_limit ? r->torque_limit : tau;
        }
        r->tr_applied[k] = tau;
        eng_plant_step(s, tau, &r->dist[k * r->substeps], r->substeps, r->h, r->ends, r->slopes, r->n_seg);
        /* host.sim.domain_check: the model ends where the robot lies on the slope */
        if (!(isfinite(s[0]) && isfinite(s[1]) && isfinite(s[2]) && isfinite(s[3]))) {
            r->k++;
            r->abort_code = ENG_ABORT_NAN;
            return ENG_ABORT;
        }
        if (fabs(s[2] + plant_phi(s[0], r->ends, r->slopes, r->n_seg)) >= M_PI / 2) {
            r->k++;
            r->abort_code = ENG_ABORT_FELL;
            return ENG_ABORT;
        }
        if (r->silent >= r->abort_after_silent) {
            r->k++;
            r->abort_code = ENG_ABORT_SILENT;
            return ENG_ABORT;
        }
    }
    return ENG_DONE;
}

/* SCHED_FIFO at `priority` (0: leave the policy), pin to `cpu` (-1: leave), mlockall when
 * `lock`. Returns a bitmask of what took effect: 1 FIFO, 2 affinity, 4 memory locked. */
int eng_rt_setup(int priority, int cpu, int lock)
{
    int ok = 0;
    if (priority > 0) {
        struct sched_param sp;
        memset(&sp, 0, sizeof sp);
        sp.sched_priority = priority;
        if (sched_setscheduler(0, SCHED_FIFO, &sp) == 0) {
            ok |= 1;
        }
    }
    if (cpu >= 0) {
        cpu_set_t set;
        CPU_ZERO(&set);
        CPU_SET(cpu, &set);
        if (sched_setaffinity(0, sizeof set, &set) == 0) {
            ok |= 2;
        }
    }
    if (lock && mlockall(MCL_CURRENT | MCL_FUTURE) == 0) {
        ok |= 4;
    }
    return ok;
}

void eng_rt_release(void)
{
    struct sched_param sp;
    memset(&sp, 0, sizeof sp);
    (void)sched_setscheduler(0, SCHED_OTHER, &sp);
    (void)munlockall();
}
