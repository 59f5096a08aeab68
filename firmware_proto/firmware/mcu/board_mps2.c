/* Board: Arm MPS2 AN385 as QEMU models it (qemu-system-arm -M mps2-an385). UART0 = the host port,
 * UART1 = the sensor link to hil_sim, SysTick = the millisecond clock. No CAN, no e-stop pin, no
 * storage: a QEMU run boots fresh like the Python device (a new QEMU is a new board). */
#include "board.h"

#define UART0 0x40004000u
#define UART1 0x40005000u
#define REG(a) (*(volatile uint32_t *)(a))
#define DATA(u) REG((u) + 0x0u)
#define STATE(u) REG((u) + 0x4u) /* bit 0: TX full, bit 1: RX full */
#define CTRL(u) REG((u) + 0x8u)  /* bit 0: TX enable, bit 1: RX enable, bit 3: RX interrupt */
#define INTCLEAR(u) REG((u) + 0xCu) /* write 2: clear the RX interrupt */
#define BAUDDIV(u) REG((u) + 0x10u)
#define NVIC_ISER REG(0xE000E100u)
#define SYST_CSR REG(0xE000E010u)
#define SYST_RVR REG(0xE000E014u)
#define SYST_CVR REG(0xE000E018u)
#define CORE_HZ 25000000u

static volatile uint32_t ms;

void SysTick_Handler(void) { ms++; }

static void uart_init(uint32_t u)
{
    BAUDDIV(u) = CORE_HZ / 1000000u; /* 1 Mbaud (QEMU passes bytes at the pty's pace anyway) */
    CTRL(u) = 3u | 8u;               /* TX, RX, RX interrupt (bit 3): a byte wakes board_idle's WFI */
}

/* UART0 RX is IRQ 0, UART1 RX IRQ 2 on the AN385; the loop reads the bytes, here only the flag clears */
void board_irq(void)
{
    INTCLEAR(UART0) = 2u;
    INTCLEAR(UART1) = 2u;
}

void board_idle(void) { __asm__ volatile("wfi"); }

void board_init(void)
{
    uart_init(UART0);
    uart_init(UART1);
    NVIC_ISER = (1u << 0) | (1u << 2);
    SYST_RVR = CORE_HZ / 1000u - 1u;
    SYST_CVR = 0;
    SYST_CSR = 7u; /* core clock, interrupt, enable */
}

uint32_t board_millis(void) { return ms; }

static int getc_(uint32_t u) { return (STATE(u) & 2u) ? (int)(DATA(u) & 0xFFu) : -1; }

static void write_(uint32_t u, const uint8_t *b, size_t n)
{
    for (size_t k = 0; k < n; k++) {
        while (STATE(u) & 1u)
            ;
        DATA(u) = b[k];
    }
}

int board_host_getc(void) { return getc_(UART0); }
void board_host_write(const uint8_t *b, size_t n) { write_(UART0, b, n); }
int board_io_getc(void) { return getc_(UART1); }
void board_io_write(const uint8_t *b, size_t n) { write_(UART1, b, n); }
int board_has_feedback(void) { return 1; }

int board_can_recv(uint16_t *id, uint8_t *data, uint8_t *dlc)
{
    (void)id, (void)data, (void)dlc;
    return 0;
}

void board_can_send(uint16_t id, const uint8_t *data, uint8_t dlc) { (void)id, (void)data, (void)dlc; }
void board_servo_pulse(uint8_t channel, uint16_t us) { (void)channel, (void)us; } /* reported on UART1 */
int board_estop_pressed(void) { return 0; }

int board_storage_read(uint8_t slot, uint8_t *buf, uint16_t n)
{
    (void)slot, (void)buf, (void)n;
    return 0;
}

void board_storage_write(uint8_t slot, const uint8_t *buf, uint16_t n) { (void)slot, (void)buf, (void)n; }
