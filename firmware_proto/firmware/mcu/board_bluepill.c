/* Board: STM32F103C8 "Blue Pill" (Cortex-M3, 8 MHz crystal), register level, no vendor library.
 *
 *   USART1 PA9 TX / PA10 RX   host link at 1 Mbaud (a 3.3 V USB-serial adapter), RX by interrupt into a ring
 *   TIM2 CH1..3 PA0 PA1 PA2   servo pulses, 50 Hz, 1 us resolution (shoulder, elbow, pen); 0 = no pulses
 *   PB12                      e-stop: a normally-closed contact to GND; open (pressed, or a cut wire) = e-stop
 *   USART3 PB10 TX            telemetry out: the 'S' frames of main.c (pulse widths), for a logic analyser
 *   PC13                      LED (low = on): lit while torque is on
 *   flash pages 62 and 63     the two storage slots (0x0800F800, 0x0800FC00); the image links below them
 *
 * Clock: HSE 8 MHz x 9 = 72 MHz (USART1 divider 4.5 = 1 Mbaud exactly); if the crystal does not start
 * within a bounded wait, HSI / 2 x 16 = 64 MHz (divider 4.0). QEMU's stm32vldiscovery (the STM32F100, the
 * same USART1, SysTick and memory map) has no RCC model, whose registers read 0, and clocks the core at a
 * fixed 24 MHz; a zero RCC_CR (impossible on silicon: HSI is on at reset) selects that. */
#include "board.h"

#define REG(a) (*(volatile uint32_t *)(a))
#define RCC 0x40021000u
#define RCC_CR REG(RCC + 0x00u)
#define RCC_CFGR REG(RCC + 0x04u)
#define RCC_APB2ENR REG(RCC + 0x18u)
#define RCC_APB1ENR REG(RCC + 0x1Cu)
#define FLASH_ACR REG(0x40022000u)
#define FLASH_KEYR REG(0x40022004u)
#define FLASH_SR REG(0x4002200Cu)
#define FLASH_CR REG(0x40022010u)
#define FLASH_AR REG(0x40022014u)
#define GPIOA 0x40010800u
#define GPIOB 0x40010C00u
#define GPIOC 0x40011000u
#define CRL(g) REG((g) + 0x00u)
#define CRH(g) REG((g) + 0x04u)
#define IDR(g) REG((g) + 0x08u)
#define ODR(g) REG((g) + 0x0Cu)
#define BSRR(g) REG((g) + 0x10u)
#define USART1 0x40013800u
#define USART3 0x40004800u
#define SR(u) REG((u) + 0x00u) /* bit 5 RXNE, bit 7 TXE, bit 3 ORE */
#define DR(u) REG((u) + 0x04u)
#define BRR(u) REG((u) + 0x08u)
#define CR1(u) REG((u) + 0x0Cu) /* bit 13 UE, bit 5 RXNEIE, bit 3 TE, bit 2 RE */
#define TIM2 0x40000000u
#define TIM(o) REG(TIM2 + (o))
#define NVIC_ISER1 REG(0xE000E104u)
#define SYST_CSR REG(0xE000E010u)
#define SYST_RVR REG(0xE000E014u)
#define SYST_CVR REG(0xE000E018u)
#define USART1_IRQ 37u
#define WAIT 200000u /* bounded waits: a clock that does not start, a flash that stays busy */

#define SLOT_ADDR(s) (0x0800F800u + 0x400u * (s))

static volatile uint32_t ms;
static volatile uint8_t rx_ring[256], rx_head, rx_tail; /* written by the interrupt, read by the loop */
static volatile uint32_t rx_overruns;

void SysTick_Handler(void) { ms++; }

/* every external interrupt lands here (startup.c); only USART1 RX is enabled */
void board_irq(void)
{
    while (SR(USART1) & ((1u << 5) | (1u << 3))) { /* RXNE or overrun: reading DR clears both */
        uint8_t b = (uint8_t)DR(USART1);
        if ((uint8_t)(rx_head + 1u) == rx_tail) {
            rx_overruns++; /* the ring is full: the byte is lost, the frame's CRC will say so */
            continue;
        }
        rx_ring[rx_head] = b;
        rx_head = (uint8_t)(rx_head + 1u);
    }
}

static int wait_set(volatile uint32_t *reg, uint32_t mask, uint32_t want)
{
    for (uint32_t k = 0; k < WAIT; k++)
        if ((*reg & mask) == want)
            return 1;
    return 0;
}

static uint32_t clock_init(void)
{
    if (RCC_CR == 0)
        return 24000000u; /* QEMU's model: no RCC, a fixed 24 MHz core */
    FLASH_ACR = 0x12u;    /* prefetch on, two wait states (needed above 48 MHz) */
    RCC_CR |= 1u << 16;   /* HSEON */
    int hse = wait_set(&RCC_CR, 1u << 17, 1u << 17);
    /* PLL: HSE x 9 or HSI/2 x 16; APB1 = HCLK / 2 (36 MHz max), APB2 = HCLK */
    RCC_CFGR = (hse ? (1u << 16) | (7u << 18) : (14u << 18)) | (4u << 8);
    RCC_CR |= 1u << 24; /* PLLON */
    if (!wait_set(&RCC_CR, 1u << 25, 1u << 25)) {
        FLASH_ACR = 0x10u;
        return 8000000u; /* no PLL: HSI (this board then cannot do 1 Mbaud; the host sees no replies) */
    }
    RCC_CFGR |= 2u; /* system clock = PLL */
    wait_set(&RCC_CFGR, 0xCu, 0x8u);
    return hse ? 72000000u : 64000000u;
}

void board_init(void)
{
    uint32_t hz = clock_init();
    RCC_APB2ENR |= (1u << 0) | (1u << 2) | (1u << 3) | (1u << 4) | (1u << 14); /* AFIO, GPIOA/B/C, USART1 */
    RCC_APB1ENR |= (1u << 0) | (1u << 18);                                      /* TIM2, USART3 */
    CRL(GPIOA) = (CRL(GPIOA) & ~0xFFFu) | 0xAAAu;                  /* PA0..2: alternate push-pull, 2 MHz */
    CRH(GPIOA) = (CRH(GPIOA) & ~0xFF0u) | 0x4B0u;                  /* PA9 AF push-pull 50 MHz, PA10 input */
    CRH(GPIOB) = (CRH(GPIOB) & ~0xF0F00u) | 0x80B00u;              /* PB10 AF push-pull, PB12 input pull */
    ODR(GPIOB) |= 1u << 12;                                        /* ... up */
    CRH(GPIOC) = (CRH(GPIOC) & ~0xF00000u) | 0x200000u;            /* PC13 output */
    BSRR(GPIOC) = 1u << 13;                                        /* LED off */
    /* USART1 on APB2 (= HCLK), USART3 on APB1 (= HCLK / 2); BRR = clock / baud, 4 fraction bits */
    BRR(USART1) = hz / 1000000u;
    CR1(USART1) = (1u << 13) | (1u << 5) | (1u << 3) | (1u << 2);
    BRR(USART3) = hz / 2u / 1000000u;
    CR1(USART3) = (1u << 13) | (1u << 3);
    NVIC_ISER1 = 1u << (USART1_IRQ - 32u);
    /* TIM2 (clock = 2 x APB1 = HCLK): 1 MHz count, 20 ms period, PWM mode 1 on CH1..3, preloaded */
    TIM(0x28) = hz / 1000000u - 1u; /* PSC */
    TIM(0x2C) = 19999u;             /* ARR */
    TIM(0x18) = 0x6868u;            /* CCMR1: OC1, OC2 PWM 1 + preload */
    TIM(0x1C) = 0x68u;              /* CCMR2: OC3 */
    TIM(0x34) = TIM(0x38) = TIM(0x3C) = 0;
    TIM(0x20) = 0x111u; /* CCER: CH1..3 out */
    TIM(0x14) = 1u;     /* EGR: load PSC / ARR */
    TIM(0x00) = 0x81u;  /* CR1: ARPE, counter on */
    SYST_RVR = hz / 1000u - 1u;
    SYST_CVR = 0;
    SYST_CSR = 7u; /* core clock, interrupt, enable */
}

uint32_t board_millis(void) { return ms; }

int board_host_getc(void)
{
    if (rx_tail == rx_head)
        return -1;
    uint8_t b = rx_ring[rx_tail];
    rx_tail = (uint8_t)(rx_tail + 1u);
    return b;
}

static void write_(uint32_t u, const uint8_t *b, size_t n)
{
    for (size_t k = 0; k < n; k++) {
        wait_set(&SR(u), 1u << 7, 1u << 7); /* TXE */
        DR(u) = b[k];
    }
}

void board_host_write(const uint8_t *b, size_t n) { write_(USART1, b, n); }
void board_io_write(const uint8_t *b, size_t n) { write_(USART3, b, n); }
int board_io_getc(void) { return -1; } /* hobby servos: nothing measured comes back */
int board_has_feedback(void) { return 0; }

int board_can_recv(uint16_t *id, uint8_t *data, uint8_t *dlc)
{
    (void)id, (void)data, (void)dlc;
    return 0; /* no CAN transceiver on this board (the F103's bxCAN shares its RAM with USB) */
}

void board_can_send(uint16_t id, const uint8_t *data, uint8_t dlc) { (void)id, (void)data, (void)dlc; }

void board_servo_pulse(uint8_t channel, uint16_t us)
{
    static const uint32_t ccr[3] = {0x34u, 0x38u, 0x3Cu};
    if (channel < 3)
        TIM(ccr[channel]) = us; /* takes effect at the next period: a pulse is never cut short */
    static uint32_t on; /* channels pulsing */
    on = us ? on | (1u << channel) : on & ~(1u << channel);
    BSRR(GPIOC) = on ? 1u << (13 + 16) : 1u << 13;
}

int board_estop_pressed(void) { return (IDR(GPIOB) >> 12) & 1u; }

void board_idle(void) { __asm__ volatile("wfi"); }

/* ---- storage: flash pages 62 and 63 (erase = all 0xFF, program in half-words) */

int board_storage_read(uint8_t slot, uint8_t *buf, uint16_t n)
{
    const volatile uint8_t *p = (const volatile uint8_t *)SLOT_ADDR(slot);
    for (uint16_t k = 0; k < n; k++)
        buf[k] = p[k];
    return 1;
}

void board_storage_write(uint8_t slot, const uint8_t *buf, uint16_t n)
{
    /* the core stalls on flash while it is erased (~20 ms) or programmed; TIM2 keeps the pulses going */
    FLASH_KEYR = 0x45670123u, FLASH_KEYR = 0xCDEF89ABu;
    wait_set(&FLASH_SR, 1u, 0);
    FLASH_CR = 1u << 1; /* PER */
    FLASH_AR = SLOT_ADDR(slot);
    FLASH_CR = (1u << 1) | (1u << 6); /* STRT */
    wait_set(&FLASH_SR, 1u, 0);
    FLASH_CR = 1u; /* PG */
    volatile uint16_t *dst = (volatile uint16_t *)SLOT_ADDR(slot);
    for (uint16_t k = 0; k < n; k = (uint16_t)(k + 2u)) {
        uint16_t hi = k + 1u < n ? buf[k + 1u] : 0xFFu;
        dst[k / 2u] = (uint16_t)(buf[k] | hi << 8);
        wait_set(&FLASH_SR, 1u, 0);
    }
    FLASH_CR = 1u << 7; /* LOCK */
}
