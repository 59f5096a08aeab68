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

/* external interrupts 0..7 all go to the board (it enables and clears its own) */
void board_irq(void);

__attribute__((section(".vectors"), used)) static void (*const vectors[16 + 8])(void) = {
    (void (*)(void))(uintptr_t)&_estack, Reset_Handler, fault, fault, fault, fault, fault, 0, 0, 0, 0, fault, fault, 0,
    fault, SysTick_Handler, board_irq, board_irq, board_irq, board_irq, board_irq, board_irq, board_irq, board_irq,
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
