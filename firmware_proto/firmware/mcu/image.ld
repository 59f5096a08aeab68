/* The size budget as a link: a small Cortex-M0+ with 32 KB flash and 8 KB RAM (the link fails
 * when the image does not fit). QEMU mps2-an385 runs the same image: its code SRAM is at 0, data
 * SRAM at 0x20000000, and its Cortex-M3 executes ARMv6-M code. */
MEMORY
{
    FLASH (rx) : ORIGIN = 0x00000000, LENGTH = 32K
    RAM (rwx) : ORIGIN = 0x20000000, LENGTH = 8K
}
INCLUDE sections.ld
