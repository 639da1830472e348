/* Shared by board_f103.c and board_f100.c: the F1 RCC/GPIO/AFIO layout (RM0008 s.7.3,
 * s.9.2-9.4; RM0041 s.6.3, s.7.2 for the value line, same offsets). Included, not compiled. */
#define RCC_BASE 0x40021000u
#define RCC_CR      REG32(RCC_BASE + 0x00u)
#define RCC_CFGR    REG32(RCC_BASE + 0x04u)
#define RCC_APB2ENR REG32(RCC_BASE + 0x18u)
#define RCC_APB1ENR REG32(RCC_BASE + 0x1Cu)
#define RCC_CSR     REG32(RCC_BASE + 0x24u)
#define RCC_CR_HSEON   (1u << 16)
#define RCC_CR_HSERDY  (1u << 17)
#define RCC_CR_PLLON   (1u << 24)
#define RCC_CR_PLLRDY  (1u << 25)
#define RCC_CFGR_SW_PLL  (2u << 0)
#define RCC_CFGR_SWS_MSK (3u << 2)
#define RCC_CFGR_SWS_PLL (2u << 2)
#define RCC_CFGR_PLLSRC_HSE (1u << 16)
#define RCC_CFGR_PLLMUL(x) (((x) - 2u) << 18)
#define RCC_CSR_RMVF     (1u << 24)
#define RCC_CSR_IWDGRSTF (1u << 29)
#define RCC_APB2ENR_AFIO   (1u << 0)
#define RCC_APB2ENR_IOPA   (1u << 2)
#define RCC_APB2ENR_IOPB   (1u << 3)
#define RCC_APB2ENR_USART1 (1u << 14)
#define RCC_APB1ENR_CAN    (1u << 25)

#define FLASH_ACR REG32(0x40022000u)

#define AFIO_MAPR REG32(0x40010004u)
#define GPIOA_BASE 0x40010800u
#define GPIOB_BASE 0x40010C00u
#define GPIO_CRH(b) REG32((b) + 0x04u)
#define GPIO_ODR(b) REG32((b) + 0x0Cu)
/* CNF/MODE nibbles (RM0008 s.9.2.2) */
#define PIN_AF_PP_50MHZ 0xBu
#define PIN_IN_PULL     0x8u

#define WAIT_LOOPS 100000u

static int wait_set(volatile uint32_t *reg, uint32_t mask, uint32_t want)
{
    for (uint32_t i = 0u; i < WAIT_LOOPS; i++) {
        if ((*reg & mask) == want) {
            return 1;
        }
    }
    return 0;
}

static void set_crh(uint32_t base, uint32_t pin, uint32_t nibble)
{
    uint32_t sh = (pin - 8u) * 4u;
    GPIO_CRH(base) = (GPIO_CRH(base) & ~(0xFu << sh)) | (nibble << sh);
}

/* USART1: PA9 TX (AF push-pull), PA10 RX (input with pull-up). */
static void usart1_pins(void)
{
    set_crh(GPIOA_BASE, 9u, PIN_AF_PP_50MHZ);
    set_crh(GPIOA_BASE, 10u, PIN_IN_PULL);
    GPIO_ODR(GPIOA_BASE) |= (1u << 10);
}

uint8_t board_reset_was_iwdg(void)
{
    uint32_t csr = RCC_CSR;
    RCC_CSR |= RCC_CSR_RMVF;
    return (uint8_t)((csr & RCC_CSR_IWDGRSTF) != 0u);
}

/* HSE 8 MHz * mul through the PLL; on a dead crystal stay on HSI 8 MHz (nominal = 0). */
static void f1_clock(board_clocks_t *c, uint32_t mul, uint32_t flash_acr, uint32_t cfgr_ppre)
{
    c->sysclk_hz = BOARD_SYSCLK_NOMINAL;
    c->pclk1_hz = BOARD_PCLK1_NOMINAL;
    c->pclk2_hz = BOARD_PCLK2_NOMINAL;
    c->nominal = 1u;
    c->emulated = 0u;
    if (RCC_CR == 0u) { /* silicon reads HSION|HSIRDY after reset; QEMU's RCC reads 0 */
        c->emulated = 1u;
        return;
    }
    RCC_CR |= RCC_CR_HSEON;
    if (!wait_set(&RCC_CR, RCC_CR_HSERDY, RCC_CR_HSERDY)) {
        RCC_CR &= ~RCC_CR_HSEON;
        c->sysclk_hz = 8000000u;
        c->pclk1_hz = 8000000u;
        c->pclk2_hz = 8000000u;
        c->nominal = 0u;
        return;
    }
    FLASH_ACR = flash_acr;
    RCC_CFGR = cfgr_ppre | RCC_CFGR_PLLSRC_HSE | RCC_CFGR_PLLMUL(mul);
    RCC_CR |= RCC_CR_PLLON;
    if (!wait_set(&RCC_CR, RCC_CR_PLLRDY, RCC_CR_PLLRDY)) {
        c->sysclk_hz = 8000000u; /* still on HSI */
        c->pclk1_hz = 8000000u;
        c->pclk2_hz = 8000000u;
        c->nominal = 0u;
        return;
    }
    RCC_CFGR |= RCC_CFGR_SW_PLL;
    (void)wait_set(&RCC_CFGR, RCC_CFGR_SWS_MSK, RCC_CFGR_SWS_PLL);
}
