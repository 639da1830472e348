/* STM32F405 clock tree and pins. Registers from RM0090 (rev 19). */
#include "board.h"
#include "cortexm.h"

/* RCC, RM0090 s.7.3 */
#define RCC_BASE 0x40023800u
#define RCC_CR      REG32(RCC_BASE + 0x00u)
#define RCC_PLLCFGR REG32(RCC_BASE + 0x04u)
#define RCC_CFGR    REG32(RCC_BASE + 0x08u)
#define RCC_AHB1ENR REG32(RCC_BASE + 0x30u)
#define RCC_APB1ENR REG32(RCC_BASE + 0x40u)
#define RCC_APB2ENR REG32(RCC_BASE + 0x44u)
#define RCC_CSR     REG32(RCC_BASE + 0x74u)
#define RCC_CR_HSION   (1u << 0)
#define RCC_CR_HSEON   (1u << 16)
#define RCC_CR_HSERDY  (1u << 17)
#define RCC_CR_PLLON   (1u << 24)
#define RCC_CR_PLLRDY  (1u << 25)
#define RCC_CFGR_SW_PLL  (2u << 0)
#define RCC_CFGR_SWS_MSK (3u << 2)
#define RCC_CFGR_SWS_PLL (2u << 2)
#define RCC_CFGR_PPRE1_DIV4 (5u << 10)
#define RCC_CFGR_PPRE2_DIV2 (4u << 13)
#define RCC_PLLCFGR_SRC_HSE (1u << 22)
#define RCC_CSR_RMVF     (1u << 24)
#define RCC_CSR_IWDGRSTF (1u << 29)

/* Flash interface, RM0090 s.3.9.1: 5 wait states for 150..168 MHz at 2.7..3.6 V (table 10). */
#define FLASH_ACR REG32(0x40023C00u)
#define FLASH_ACR_5WS   5u
#define FLASH_ACR_PRFTEN (1u << 8)
#define FLASH_ACR_ICEN   (1u << 9)
#define FLASH_ACR_DCEN   (1u << 10)

/* GPIO, RM0090 s.8.4 */
#define GPIOA_BASE 0x40020000u
#define GPIOB_BASE 0x40020400u
#define GPIO_MODER(b)   REG32((b) + 0x00u)
#define GPIO_OSPEEDR(b) REG32((b) + 0x08u)
#define GPIO_PUPDR(b)   REG32((b) + 0x0Cu)
#define GPIO_AFRH(b)    REG32((b) + 0x24u)

#define HSE_HZ 8000000u   /* crystal on the board: change here for another board */
#define HSI_HZ 16000000u
#define WAIT_LOOPS 200000u /* bounded start-up waits: ~several ms at 16 MHz, HSE needs ~2 ms */

static int wait_set(volatile uint32_t *reg, uint32_t mask, uint32_t want)
{
    for (uint32_t i = 0u; i < WAIT_LOOPS; i++) {
        if ((*reg & mask) == want) {
            return 1;
        }
    }
    return 0;
}

/* PLL: VCO = src/M * 336 = 336 MHz (M = 8 for the 8 MHz HSE, 16 for HSI), SYSCLK = VCO/2 =
 * 168 MHz, Q = 7 -> 48 MHz (RM0090 s.7.3.2). AHB /1, APB1 /4 = 42 MHz, APB2 /2 = 84 MHz. */
void board_clock_init(board_clocks_t *c)
{
    c->sysclk_hz = BOARD_SYSCLK_NOMINAL;
    c->pclk1_hz = BOARD_PCLK1_NOMINAL;
    c->pclk2_hz = BOARD_PCLK2_NOMINAL;
    c->nominal = 1u;
    c->emulated = 0u;
    if (RCC_CR == 0u) {
        /* Real silicon always reads HSION|HSIRDY here after reset; an all-zero RCC is
         * QEMU's unimplemented device, whose clocks are fixed at the nominal tree. */
        c->emulated = 1u;
        return;
    }
    uint32_t src_hz = HSE_HZ;
    uint32_t pll_src = RCC_PLLCFGR_SRC_HSE;
    RCC_CR |= RCC_CR_HSEON;
    if (!wait_set(&RCC_CR, RCC_CR_HSERDY, RCC_CR_HSERDY)) {
        /* No crystal: HSI/16 gives the same 1 MHz PLL input, so the same 168 MHz tree. */
        RCC_CR &= ~RCC_CR_HSEON;
        src_hz = HSI_HZ;
        pll_src = 0u;
        c->nominal = 0u;
    }
    uint32_t m = src_hz / 1000000u;
    RCC_PLLCFGR = m | (336u << 6) | (0u << 16) | pll_src | (7u << 24);
    RCC_CR |= RCC_CR_PLLON;
    if (!wait_set(&RCC_CR, RCC_CR_PLLRDY, RCC_CR_PLLRDY)) {
        c->sysclk_hz = HSI_HZ; /* stay on HSI: slow but alive */
        c->pclk1_hz = HSI_HZ;
        c->pclk2_hz = HSI_HZ;
        c->nominal = 0u;
        return;
    }
    FLASH_ACR = FLASH_ACR_5WS | FLASH_ACR_PRFTEN | FLASH_ACR_ICEN | FLASH_ACR_DCEN;
    RCC_CFGR = RCC_CFGR_PPRE1_DIV4 | RCC_CFGR_PPRE2_DIV2; /* prescalers before the switch */
    RCC_CFGR |= RCC_CFGR_SW_PLL;
    (void)wait_set(&RCC_CFGR, RCC_CFGR_SWS_MSK, RCC_CFGR_SWS_PLL);
}

/* USART1: PA9 TX, PA10 RX, AF7. CAN1: PB8 RX, PB9 TX, AF9 (RM0090 s.8.3.2; datasheet table 9). */
void board_pins_init(void)
{
    RCC_AHB1ENR |= (1u << 0) | (1u << 1); /* GPIOA, GPIOB */
    RCC_APB2ENR |= (1u << 4);             /* USART1 */
    RCC_APB1ENR |= (1u << 25);            /* CAN1 */
    (void)RCC_APB1ENR;                    /* read back: clock on before first access */

    GPIO_MODER(GPIOA_BASE) = (GPIO_MODER(GPIOA_BASE) & ~((3u << 18) | (3u << 20))) | (2u << 18) | (2u << 20);
    GPIO_OSPEEDR(GPIOA_BASE) |= (2u << 18);
    GPIO_PUPDR(GPIOA_BASE) = (GPIO_PUPDR(GPIOA_BASE) & ~(3u << 20)) | (1u << 20); /* RX idle high */
    GPIO_AFRH(GPIOA_BASE) = (GPIO_AFRH(GPIOA_BASE) & ~((0xFu << 4) | (0xFu << 8))) | (7u << 4) | (7u << 8);

    GPIO_MODER(GPIOB_BASE) = (GPIO_MODER(GPIOB_BASE) & ~((3u << 16) | (3u << 18))) | (2u << 16) | (2u << 18);
    GPIO_OSPEEDR(GPIOB_BASE) |= (2u << 18);
    GPIO_PUPDR(GPIOB_BASE) = (GPIO_PUPDR(GPIOB_BASE) & ~(3u << 16)) | (1u << 16);
    GPIO_AFRH(GPIOB_BASE) = (GPIO_AFRH(GPIOB_BASE) & ~((0xFu << 0) | (0xFu << 4))) | (9u << 0) | (9u << 4);
}

uint8_t board_reset_was_iwdg(void)
{
    uint32_t csr = RCC_CSR;
    RCC_CSR |= RCC_CSR_RMVF;
    return (uint8_t)((csr & RCC_CSR_IWDGRSTF) != 0u);
}

/* 1 Mbit/s at APB1 = 42 MHz: BRP = 3 -> 14 MHz, 14 tq = 1 + BS1 11 + BS2 2, sample at 85.7 %,
 * SJW 1 (RM0090 s.32.7.7, BTR fields hold value - 1). */
uint32_t board_can_btr(const board_clocks_t *c)
{
    if (c->pclk1_hz != 42000000u) {
        return 0u;
    }
    return (0u << 24) | ((2u - 1u) << 20) | ((11u - 1u) << 16) | (3u - 1u);
}
