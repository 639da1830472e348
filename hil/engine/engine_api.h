/* Interface of the HIL engine (hil/engine/engine.c). cffi parses this file as its cdef, so
 * it holds plain declarations and integer #defines only: no #include, no expressions. */

#define ENG_LINK_SERIAL 0  /* fd: a tty, pty or TCP socket carrying COBS/CRC packets */
#define ENG_LINK_CAN 1     /* fd: a SocketCAN raw socket, classic frames (5 + 1 a step) */
#define ENG_LINK_CANFD 2   /* fd: a SocketCAN raw socket with CAN_RAW_FD_FRAMES (1 + 1) */

#define ENG_DONE 0         /* every step ran */
#define ENG_EINTR 1        /* a signal arrived: Python handles it, then calls eng_run again */
#define ENG_ABORT 2        /* ended early: see abort_code */

#define ENG_ABORT_SILENT 1     /* abort_after_silent steps in a row without a reply */
#define ENG_ABORT_LINK_LOST 2  /* EOF, hang-up or an I/O error on the link */
#define ENG_ABORT_BAD_ARGS 3   /* a field of eng_run_t is out of range (a harness bug) */
#define ENG_ABORT_NAN 4        /* the plant state became non-finite (diverged) */
#define ENG_ABORT_FELL 5       /* |theta + phi| reached pi/2: the robot lies on the slope */

#define EV_STATUS 1        /* STATUS frame: a = fault | mode << 8, b = last_seq; t = receive time */
#define EV_BAD_FRAME 2     /* unknown id or wrong length: a = id, b = len */
#define EV_STALE_SEQ 3     /* TORQUE with another seq: a = seq got, b = seq expected */
#define EV_NO_REPLY 4      /* no TORQUE(seq) within reply_timeout */
#define EV_OVERRUN 5       /* real time: a = whole periods lost before this step, b = 1 if the
                            * previous reply was late (the device's), 0 if the loop's own */
#define EV_BAD_PACKET 6    /* serial: a packet failed COBS/CRC/record checks */

typedef struct {
    int64_t step;
    int32_t kind;
    int32_t a;
    int32_t b;
    double t;              /* seconds since the run started (CLOCK_MONOTONIC) */
} eng_event_t;

typedef struct {
    double t;              /* seconds since the run started */
    uint32_t id;
    uint8_t len;
    uint8_t rx;            /* 1 = from the device */
    uint8_t data[64];
} eng_frame_t;

typedef struct {
    /* -- set by the caller -------------------------------------------------------- */
    int fd;                /* the link's file descriptor */
    int wake_fd;           /* readable when a signal arrived (Python's set_wakeup_fd), -1: none */
    int link;              /* ENG_LINK_* */
    int realtime;          /* 0 = lockstep (as fast as the device answers) */
    int64_t n_steps;
    int substeps;          /* RK4 substeps per control period */
    double dt;             /* control period, s */
    double h;              /* RK4 step, s */
    double torque_limit;   /* motor saturation applied to the device's torque (<= 0: none) */
    double reply_timeout;  /* s: no TORQUE(seq) within this after sending -> no reply */
    double deadline;       /* s: a reply later than this after sending is late */
    double spin;           /* real time: sleep until this long before the period, then spin */
    int64_t abort_after_silent;
    int32_t q[10];         /* fraction bits: x xdot theta thetadot x_d xdot_d xddot_d phi phi_ahead tau */
    double preview;        /* law.preview, s: phi_ahead = phi(x + preview * xdot_d) when > 0, else phi */
    int32_t first_cmd;     /* cmd of step 0 (1 = RESET: clears faults latched before the run) */
    int32_t compact;       /* 1: the compact classic profile (hil/compact.py Sender, compact.h) */
    int32_t control_hz;    /* compact: the device's control rate (its decoding's T) */
    int32_t keepalive;     /* compact: each REF kind at least every this many periods */
    double x_origin;       /* compact: where the robot is armed (odometry 0) */
    double thr_x;          /* compact: REF_TRAJ when the device's x_d is off by more, m */
    double thr_v;          /* ... or its xdot_d, m/s */
    double thr_a;          /* compact: REF_SLOPE when the held xddot_d is off by more, m/s^2 */
    int32_t n_seg;         /* terrain: segment i covers [ends[i-1], ends[i]) */
    const double *ends;    /* n_seg - 1 */
    const double *slopes;  /* n_seg, rad */
    const double *ref;     /* n_steps x 3: x_d, xdot_d, xddot_d at each step */
    const double *noise;   /* n_steps: added to theta (measurement noise) */
    const double *dist;    /* n_steps x substeps: disturbance torque during each substep */
    double state[4];       /* x, xdot, theta, thetadot: initial, then current */
    /* -- trace, one row per step, preallocated by the caller ------------------------- */
    double *tr_state;      /* n x 4: true state at the start of the step */
    double *tr_in;         /* n x 9: the physical law inputs (theta with noise) */
    int32_t *tr_raw;       /* n x 9: what went on the wire (compact: what the device decodes) */
    int32_t *tr_tau;       /* n: raw torque of TORQUE(seq), 0 without a reply */
    uint8_t *tr_flags;
    uint8_t *tr_fault;
    uint8_t *tr_got;       /* 1 = TORQUE(seq) arrived */
    double *tr_applied;    /* n: torque held on the plant over the period, N m */
    double *tr_sched;      /* n: real time: the period's start; lockstep: the send time */
    double *tr_send;       /* n: when the step's first byte went out */
    double *tr_rx;         /* n: when TORQUE(seq) arrived (NaN: never) */
    eng_event_t *events;   /* ring of the first events_cap events; events_n counts all */
    int64_t events_cap;
    int64_t events_n;
    eng_frame_t *frames;   /* traffic log (NULL: none); frames_n counts all, first frames_cap kept */
    int64_t frames_cap;
    int64_t frames_n;
    /* -- counters and resumable state, written by eng_run ------------------------------ */
    int64_t k;             /* next step to run */
    int64_t silent;
    int64_t tx_frames;
    int64_t rx_frames;
    int64_t status_frames;
    int64_t bad_frames;
    int64_t rx_packets;    /* serial: packets that ended (good or bad) */
    int64_t bad_packets;   /* serial: bad packets after the first good one */
    int64_t resync_packets; /* serial: bad packets before it (we opened the link mid-packet) */
    int64_t stale;
    int64_t no_reply;
    int64_t missed_loop;   /* real time: periods lost by the loop itself */
    int64_t missed_device; /* real time: periods lost waiting for a late reply */
    int64_t tx_short;      /* writes that could not complete at once (EAGAIN) */
    int64_t ref_frames;    /* compact: REF_TRAJ + REF_SLOPE frames sent */
    int32_t prev_late;
    int32_t abort_code;
    int32_t abort_errno;   /* errno of the failed call; -1: the other end closed the connection */
    int32_t started;
    int32_t waiting;       /* 1: step k went out at cur_send, its reply is awaited */
    double cur_send;
    double t0;             /* CLOCK_MONOTONIC at the start, s */
    double anchor;         /* real time: schedule origin (moves forward after an overrun) */
} eng_run_t;

int eng_run(eng_run_t *r);
double eng_now(void);
int eng_rt_setup(int priority, int cpu, int lock);
void eng_rt_release(void);
void eng_plant_step(double *state, double tau, const double *dist_sub, int substeps, double h,
                    const double *ends, const double *slopes, int32_t n_seg);
double eng_phi(double x, const double *ends, const double *slopes, int32_t n_seg);
int32_t eng_quantise(double v, int32_t q);
