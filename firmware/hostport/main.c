/* uprise-fw-host: the firmware application as a Linux process (docs/interfaces.md s.5).
 * The same app/ and common/ code as the STM32 image; only the transport and the tick
 * differ: SocketCAN or a tty/pty instead of bxCAN/USART, CLOCK_MONOTONIC instead of SysTick. */
#define _GNU_SOURCE /* cfmakeraw, ppoll; also brings _POSIX_C_SOURCE */
#define _XOPEN_SOURCE 600 /* posix_openpt, grantpt, unlockpt, ptsname */

#include <errno.h>
#include <fcntl.h>
#include <net/if.h>
#include <poll.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <linux/can.h>
#include <linux/can/raw.h>

#include "app.h"
#include "canframe.h"
#include "serlink.h"
#include "uprise_law.h"
#include "uprise_proto.h"

#define PROG "uprise-fw-host"

enum link_kind { LINK_NONE, LINK_CAN, LINK_SERIAL };

static enum link_kind g_kind = LINK_NONE;
static int g_fd = -1;
static serlink_t g_ser;
static volatile sig_atomic_t g_stop = 0;
static unsigned long g_tx_dropped = 0u;
static int g_can_fd = 0; /* --fd: CAN_RAW_FD_FRAMES on, STATE_FD accepted */

static int64_t now_ns(void)
{
    struct timespec ts;
    (void)clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + (int64_t)ts.tv_nsec;
}

static void die(const char *what, const char *detail)
{
    fprintf(stderr, PROG ": error: %s%s%s\n", what, detail ? ": " : "", detail ? detail : "");
    exit(2);
}

static void on_signal(int sig)
{
    (void)sig;
    g_stop = 1;
}

/* Serial replies go through a transmit queue that the main loop drains when the link can
 * take bytes (POLLOUT): a write never waits. A packet that does not fit in the queue whole
 * (nobody reading the pty) is dropped and counted, like a UART driver whose DMA buffer is
 * full; packets that fit are never cut, so the stream stays decodable. */
#define TXQ_SIZE 4096u
static uint8_t g_txq[TXQ_SIZE];
static size_t g_txq_head = 0u; /* next byte to write */
static size_t g_txq_len = 0u;  /* bytes queued */

static void txq_drain(void)
{
    while (g_txq_len > 0u) { /* bounded: every pass writes or returns */
        size_t chunk = TXQ_SIZE - g_txq_head;
        if (chunk > g_txq_len) {
            chunk = g_txq_len;
        }
        ssize_t n = write(g_fd, g_txq + g_txq_head, chunk);
        if (n <= 0) {
            return; /* EAGAIN (full), EINTR or an error: try again on the next POLLOUT */
        }
        g_txq_head = (g_txq_head + (size_t)n) % TXQ_SIZE;
        g_txq_len -= (size_t)n;
    }
    g_txq_head = 0u;
}

static void link_write(const uint8_t *buf, size_t len)
{
    if (len > TXQ_SIZE - g_txq_len) {
        g_tx_dropped++;
        return;
    }
    for (size_t i = 0u; i < len; i++) {
        g_txq[(g_txq_head + g_txq_len + i) % TXQ_SIZE] = buf[i];
    }
    g_txq_len += len;
    txq_drain();
}

/* A CAN frame is written whole or not at all; a full socket queue drops it (counted). */
static void can_write(const struct can_frame *f)
{
    if (write(g_fd, f, sizeof *f) != (ssize_t)sizeof *f) {
        g_tx_dropped++;
    }
}

/* Replies (TORQUE, STATUS) are classic 8-byte frames on both classic and FD sockets, so a
 * classic-only listener (candump without -fd, a bxCAN node) still reads them. */
void transport_send(uint32_t id, const uint8_t *data, uint8_t len)
{
    if (g_kind == LINK_CAN) {
        struct can_frame f;
        memset(&f, 0, sizeof f);
        f.can_id = id & CAN_SFF_MASK;
        f.can_dlc = len;
        memcpy(f.data, data, len);
        can_write(&f);
    } else if (g_kind == LINK_SERIAL) {
        (void)serlink_queue(&g_ser, (uint16_t)id, data, len);
    }
}

static int open_can(const char *ifname, int fd_frames)
{
    static const canid_t ids[] = {UPRISE_RX_IDS};
    /* classic: the ids of the bxCAN filter banks; --fd: the CAN FD-only ones too (schema) */
    const size_t n_ids = fd_frames ? UPRISE_N_RX : UPRISE_N_RX_CLASSIC;
    struct can_filter filt[sizeof ids / sizeof ids[0]];
    struct sockaddr_can addr;
    struct ifreq ifr;
    int fd = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    if (fd < 0) {
        fprintf(stderr, PROG ": error: cannot open CAN interface %s: no SocketCAN in this kernel (%s)\n",
                ifname, strerror(errno));
        exit(2);
    }
    if (strlen(ifname) >= sizeof ifr.ifr_name) {
        die("CAN interface name too long", ifname);
    }
    memset(&ifr, 0, sizeof ifr);
    strcpy(ifr.ifr_name, ifname);
    if (ioctl(fd, SIOCGIFINDEX, &ifr) < 0) {
        die("no such CAN interface", ifname);
    }
    /* Same acceptance as the bxCAN filter banks: exactly our standard ids, no RTR. */
    for (size_t i = 0u; i < n_ids; i++) {
        filt[i].can_id = ids[i];
        filt[i].can_mask = CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG;
    }
    if (setsockopt(fd, SOL_CAN_RAW, CAN_RAW_FILTER, filt, (socklen_t)(n_ids * sizeof filt[0])) < 0) {
        die("CAN_RAW_FILTER", strerror(errno));
    }
    if (fd_frames) {
        int on = 1;
        if (setsockopt(fd, SOL_CAN_RAW, CAN_RAW_FD_FRAMES, &on, sizeof on) < 0) {
            fprintf(stderr, PROG ": error: CAN interface %s: cannot enable CAN FD frames (%s)\n",
                    ifname, strerror(errno));
            exit(2);
        }
    }
    memset(&addr, 0, sizeof addr);
    addr.can_family = AF_CAN;
    addr.can_ifindex = ifr.ifr_ifindex;
    if (bind(fd, (struct sockaddr *)&addr, sizeof addr) < 0) {
        die("cannot bind to CAN interface", ifname);
    }
    if (fd_frames) {
        /* the interface itself must carry FD frames (vcan: MTU 72 = CANFD_MTU) */
        if (ioctl(fd, SIOCGIFMTU, &ifr) < 0 || ifr.ifr_mtu != (int)CANFD_MTU) {
            fprintf(stderr, PROG ": error: CAN interface %s is not CAN FD capable (MTU %d, need %d)\n",
                    ifname, ifr.ifr_mtu, (int)CANFD_MTU);
            exit(2);
        }
    }
    (void)fcntl(fd, F_SETFL, fcntl(fd, F_GETFL) | O_NONBLOCK);
    printf(fd_frames ? "CAN %s fd\n" : "CAN %s\n", ifname);
    return fd;
}

static void set_raw(int fd, const char *what)
{
    struct termios t;
    if (tcgetattr(fd, &t) < 0) {
        die("not a terminal", what);
    }
    cfmakeraw(&t);
    t.c_cc[VMIN] = 0;
    t.c_cc[VTIME] = 0;
    (void)cfsetispeed(&t, B115200);
    (void)cfsetospeed(&t, B115200);
    if (tcsetattr(fd, TCSANOW, &t) < 0) {
        die("cannot set raw mode", what);
    }
}

static int open_serial(const char *path)
{
    int fd = open(path, O_RDWR | O_NOCTTY | O_NONBLOCK);
    if (fd < 0) {
        die("cannot open serial device", path);
    }
    set_raw(fd, path);
    printf("SERIAL %s\n", path);
    return fd;
}

static int open_pty(void)
{
    int m = posix_openpt(O_RDWR | O_NOCTTY);
    if (m < 0 || grantpt(m) < 0 || unlockpt(m) < 0) {
        die("cannot create a pty", strerror(errno));
    }
    (void)fcntl(m, F_SETFL, fcntl(m, F_GETFL) | O_NONBLOCK);
    const char *name = ptsname(m);
    if (name == NULL) {
        die("ptsname failed", strerror(errno));
    }
    /* Hold the slave open ourselves: the line stays up (no EIO/HUP on the master) while the
     * harness closes and re-opens it, and raw mode set here is what the harness finds. */
    int s = open(name, O_RDWR | O_NOCTTY);
    if (s < 0) {
        die("cannot open pty slave", name);
    }
    set_raw(s, name);
    printf("PTY %s\n", name);
    return m;
}

static void usage(void)
{
    die("usage: " PROG " (--can IFACE [--fd] | --serial PATH | --pty)", NULL);
}

static void handle_rx(void)
{
    if (g_kind == LINK_CAN) {
        for (int k = 0; k < 64; k++) { /* bounded batch, poll() brings us back */
            /* canfd_frame: a classic frame (CAN_MTU bytes, len = can_dlc at the same offset)
             * and, with --fd, an FD frame (CANFD_MTU bytes) both fit. */
            struct canfd_frame f;
            ssize_t n = read(g_fd, &f, g_can_fd ? sizeof f : (size_t)CAN_MTU);
            if (n < 0) {
                return;
            }
            if (!canframe_accept((long)n, f.can_id, f.len, g_can_fd)) {
                app_on_bad_frame();
                continue;
            }
            app_on_frame(f.can_id & CAN_SFF_MASK, f.data, f.len);
        }
    } else {
        uint8_t buf[256];
        ssize_t n = read(g_fd, buf, sizeof buf);
        for (ssize_t i = 0; i < n; i++) {
            if (serlink_rx_byte(&g_ser, buf[i]) != 0) {
                serlink_flush(&g_ser); /* one reply packet per request packet */
            }
        }
    }
}

/* The control tick, from CLOCK_MONOTONIC. At most one tick per call: a tick that could not
 * run on time is dropped and the schedule restarts from now. In CI the host port runs in a
 * user-mode Linux guest where a process's clock can jump 20 ms ahead while the harness's
 * frames keep arriving every millisecond; catching up would count that jump as 20 ticks
 * without a COMMIT, a TIMEOUT the link never had. The cost: when the process itself stalls,
 * it notices a real timeout later than the MCU (whose SysTick never stalls) would. */
static void run_due_tick(int64_t *next_tick, int64_t period_ns)
{
    int64_t now = now_ns();
    if (now < *next_tick) {
        return;
    }
    app_on_tick();
    *next_tick += period_ns;
    if (now >= *next_tick) {
        *next_tick = now + period_ns; /* more than one period late: drop the missed ticks */
    }
    serlink_flush(&g_ser);
}

int main(int argc, char **argv)
{
    setvbuf(stdout, NULL, _IOLBF, 0);
    if ((argc == 3 || (argc == 4 && strcmp(argv[3], "--fd") == 0)) && strcmp(argv[1], "--can") == 0) {
        g_kind = LINK_CAN;
        g_can_fd = (argc == 4);
        g_fd = open_can(argv[2], g_can_fd);
    } else if (argc == 3 && strcmp(argv[1], "--serial") == 0) {
        g_kind = LINK_SERIAL;
        g_fd = open_serial(argv[2]);
    } else if (argc == 2 && strcmp(argv[1], "--pty") == 0) {
        g_kind = LINK_SERIAL;
        g_fd = open_pty();
    } else {
        usage();
    }
    serlink_init(&g_ser, link_write);

    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal; /* no SA_RESTART: poll() returns EINTR and we leave cleanly */
    (void)sigaction(SIGTERM, &sa, NULL);
    (void)sigaction(SIGINT, &sa, NULL);
    signal(SIGPIPE, SIG_IGN);

    /* The tick comes from CLOCK_MONOTONIC (run_due_tick), not from a timerfd: UML delivered
     * timerfd expirations late and in bursts of 20+ while frames still flowed. */
    const int64_t period_ns = 1000000000 / (int64_t)UPRISE_CONTROL_HZ;
    int64_t next_tick = now_ns() + period_ns;

    app_init((uint8_t)UPRISE_FAULT_NONE);
    serlink_flush(&g_ser);

    while (!g_stop) {
        run_due_tick(&next_tick, period_ns);
        int64_t wait_ns = next_tick - now_ns();
        if (wait_ns < 0) {
            wait_ns = 0;
        }
        struct timespec to = {(time_t)(wait_ns / 1000000000), (long)(wait_ns % 1000000000)};
        short want = (short)(POLLIN | (g_txq_len > 0u ? POLLOUT : 0));
        struct pollfd p[1] = {{g_fd, want, 0}};
        int r = ppoll(p, 1, &to, NULL);
        if (r < 0) {
            if (errno == EINTR) {
                continue;
            }
            die("poll", strerror(errno));
        }
        run_due_tick(&next_tick, period_ns);
        if (g_txq_len > 0u) {
            txq_drain(); /* on POLLOUT, and at every pass anyway: never rely on a pty's wake-up */
        }
        if ((p[0].revents & POLLIN) != 0) {
            handle_rx();
        } else if ((p[0].revents & (POLLERR | POLLNVAL)) != 0) {
            die("link closed", NULL);
        } else if ((p[0].revents & POLLHUP) != 0) {
            (void)poll(NULL, 0, 1); /* serial peer gone for now: do not spin */
        }
    }
    if (g_tx_dropped != 0u) {
        fprintf(stderr, PROG ": %lu replies dropped (link not read)\n", g_tx_dropped);
    }
    close(g_fd);
    return 0;
}
