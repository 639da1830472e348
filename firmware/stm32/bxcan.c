#include "bxcan.h"
#include "board.h"
#include "periph.h"
#include "uprise_proto.h"

#if BOARD_HAS_CAN

#define RING 16u
#define WAIT_LOOPS 100000u

static volatile can_frame_t rx_ring[RING];
static volatile uint32_t rx_head, rx_tail;
static volatile uint32_t errors;
static uint8_t ready;

static int wait_msr(uint32_t want)
{
    for (uint32_t i = 0u; i < WAIT_LOOPS; i++) {
        if ((CAN_MSR & CAN_MSR_INAK) == want) {
            return 1;
        }
    }
    return 0;
}

/* 16-bit filter image of a standard id: STID in bits 15:5, RTR = IDE = 0 (RM0090 fig. 342). */
#define F16(id) ((uint32_t)(id) << 5)

/* The classic ids the device receives; filter banks hold four each in 16-bit list mode. */
static const uint32_t rx_ids[] = {UPRISE_RX_IDS};
#define RX_BANKS ((UPRISE_N_RX_CLASSIC + 3u) / 4u)
#define RX_BANK_MASK ((1u << RX_BANKS) - 1u)
/* 14 banks on the F103's single CAN (RM0008), 28 shared on the F405: keep within 14. */
typedef char rx_banks_fit[(UPRISE_N_RX_CLASSIC >= 1u && RX_BANKS <= 14u) ? 1 : -1];

static uint32_t rx_id(uint32_t i)
{
    return rx_ids[(i < UPRISE_N_RX_CLASSIC) ? i : UPRISE_N_RX_CLASSIC - 1u];
}

int bxcan_init(uint32_t btr)
{
    ready = 0u;
    if (btr == 0u) {
        return 0;
    }
    CAN_MCR = (CAN_MCR & ~CAN_MCR_SLEEP) | CAN_MCR_INRQ;
    if (!wait_msr(CAN_MSR_INAK)) {
        return 0; /* no answer (e.g. QEMU has no CAN model): run UART-only */
    }
    CAN_MCR |= CAN_MCR_ABOM | CAN_MCR_TXFP; /* recover from bus-off; send in request order */
    CAN_BTR = btr;

    /* Filter banks in 16-bit identifier-list mode (RM0008 s.24.7.4): exactly the classic ids
     * the device receives (UPRISE_RX_IDS, from the schema), four per bank, the last one
     * repeated to fill a bank, all to FIFO0. */
    CAN_FMR |= CAN_FMR_FINIT;
    CAN_FA1R &= ~RX_BANK_MASK;
    CAN_FM1R |= RX_BANK_MASK;
    CAN_FS1R &= ~RX_BANK_MASK;
    CAN_FFA1R &= ~RX_BANK_MASK;
    for (uint32_t b = 0u; b < RX_BANKS; b++) {
        CAN_FR1(b) = F16(rx_id(4u * b)) | (F16(rx_id(4u * b + 1u)) << 16);
        CAN_FR2(b) = F16(rx_id(4u * b + 2u)) | (F16(rx_id(4u * b + 3u)) << 16);
    }
    CAN_FA1R |= RX_BANK_MASK;
    CAN_FMR &= ~CAN_FMR_FINIT;

    CAN_IER = CAN_IER_FMPIE0 | CAN_IER_FOVIE0;
    CAN_MCR &= ~CAN_MCR_INRQ;
    /* Leaving init needs 11 recessive bits on the bus; without a bus it stays pending and
     * joins later by itself, so this wait is allowed to time out. */
    (void)wait_msr(0u);
    nvic_enable(BOARD_CAN_RX0_IRQ, 0x80u);
    ready = 1u;
    return 1;
}

void CAN1_RX0_IRQHandler(void)
{
    for (uint32_t n = 0u; n < 3u; n++) { /* FIFO0 is three deep */
        if ((CAN_RF0R & CAN_RF0R_FMP0) == 0u) {
            break;
        }
        uint32_t rir = CAN_RI0R;
        uint32_t dlc = CAN_RDT0R & 0xFu;
        uint32_t lo = CAN_RDL0R;
        uint32_t hi = CAN_RDH0R;
        CAN_RF0R = CAN_RF0R_RFOM0; /* release the mailbox */
        uint32_t h = rx_head;
        if (h - rx_tail >= RING) {
            errors++;
            continue;
        }
        volatile can_frame_t *f = &rx_ring[h & (RING - 1u)];
        f->id = rir >> 21;
        f->bad = (uint8_t)((rir & (CAN_RIR_IDE | CAN_RIR_RTR)) != 0u);
        f->len = (uint8_t)(dlc > 8u ? 8u : dlc);
        for (uint32_t i = 0u; i < 4u; i++) {
            f->data[i] = (uint8_t)(lo >> (8u * i));
            f->data[4u + i] = (uint8_t)(hi >> (8u * i));
        }
        rx_head = h + 1u;
    }
    if ((CAN_RF0R & CAN_RF0R_FOVR0) != 0u) {
        CAN_RF0R = CAN_RF0R_FOVR0; /* rc_w1 */
        errors++;
    }
}

int bxcan_recv(can_frame_t *out)
{
    uint32_t t = rx_tail;
    if (t == rx_head) {
        return 0;
    }
    volatile can_frame_t *f = &rx_ring[t & (RING - 1u)];
    out->id = f->id;
    out->len = f->len;
    out->bad = f->bad;
    for (uint32_t i = 0u; i < 8u; i++) {
        out->data[i] = f->data[i];
    }
    rx_tail = t + 1u;
    return 1;
}

int bxcan_rx_pending(void)
{
    return rx_tail != rx_head;
}

int bxcan_send(uint32_t id, const uint8_t *data, uint8_t len)
{
    if (ready == 0u) {
        return -1;
    }
    for (uint32_t m = 0u; m < 3u; m++) {
        if ((CAN_TSR & (CAN_TSR_TME0 << m)) != 0u) {
            uint32_t lo = 0u;
            uint32_t hi = 0u;
            for (uint32_t i = 0u; i < 4u && i < len; i++) {
                lo |= (uint32_t)data[i] << (8u * i);
            }
            for (uint32_t i = 4u; i < 8u && i < len; i++) {
                hi |= (uint32_t)data[i] << (8u * (i - 4u));
            }
            CAN_TDTR(m) = len;
            CAN_TDLR(m) = lo;
            CAN_TDHR(m) = hi;
            CAN_TIR(m) = ((id & 0x7FFu) << 21) | CAN_TIR_TXRQ;
            return 0;
        }
    }
    errors++;
    return -1;
}

uint32_t bxcan_take_errors(void)
{
    irq_disable();
    uint32_t e = errors;
    errors = 0u;
    irq_enable();
    return e;
}

#endif /* BOARD_HAS_CAN */
