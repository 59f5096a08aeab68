/* STM32F103C8 "Blue Pill": the image in the first 62 KB of flash (pages 62 and 63 hold the storage
 * slots, board_bluepill.c), RAM held to the 8 KB budget (the chip has 20 KB; QEMU's STM32F100 has 8). */
MEMORY
{
    FLASH (rx) : ORIGIN = 0x08000000, LENGTH = 62K
    RAM (rwx) : ORIGIN = 0x20000000, LENGTH = 8K
}
INCLUDE sections.ld
