/* Cortex-M reset and vector table: copy .data, clear .bss, run main. No libc, no heap. */
#include <stddef.h>
#include <stdint.h>

extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _estack;
int main(void);
void SysTick_Handler(void);

void Reset_Handler(void);

void Reset_Handler(void)
{
    for (uint32_t *s = &_sidata, *d = &_sdata; d < &_edata;)
        *d++ = *s++;
    for (uint32_t *d = &_sbss; d < &_ebss;)
        *d++ = 0;
    main();
    for (;;)
        ;
}

static void fault(void)
{
    for (;;)
        ;
}

/* every external interrupt goes to the board (it enables and clears its own); BOARD_IRQS: how many the
 * chip has (the MPS2 AN385 uses 8, the STM32F103 60) */
void board_irq(void);
#ifndef BOARD_IRQS
#define BOARD_IRQS 8
#endif
#define IRQ4 board_irq, board_irq, board_irq, board_irq
#define IRQ8 IRQ4, IRQ4
#if BOARD_IRQS == 8
#define IRQS IRQ8
#elif BOARD_IRQS == 60
#define IRQS IRQ8, IRQ8, IRQ8, IRQ8, IRQ8, IRQ8, IRQ8, IRQ4
#else
#error "BOARD_IRQS: 8 or 60"
#endif

__attribute__((section(".vectors"), used)) static void (*const vectors[16 + BOARD_IRQS])(void) = {
    (void (*)(void))(uintptr_t)&_estack, Reset_Handler, fault, fault, fault, fault, fault, 0, 0, 0, 0, fault, fault, 0,
    fault, SysTick_Handler, IRQS,
};

/* the compiler may emit calls to these two for struct copies and clears (cantools' pack functions) */
void *memset(void *p, int v, size_t n)
{
    uint8_t *b = p;
    while (n--)
        *b++ = (uint8_t)v;
    return p;
}

void *memcpy(void *dst, const void *src, size_t n)
{
    uint8_t *d = dst;
    const uint8_t *s = src;
    while (n--)
        *d++ = *s++;
    return dst;
}
