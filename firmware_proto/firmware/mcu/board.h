/* What a board gives the firmware loop (main.c): one small function per peripheral.
 * board_mps2.c implements it for the Arm MPS2 (QEMU mps2-an385, CMSDK UARTs); a port to another MCU
 * (docs/firmware.md: RP2040) implements the same list. */
#ifndef BOARD_H
#define BOARD_H

#include <stddef.h>
#include <stdint.h>

void board_init(void);
uint32_t board_millis(void);                 /* ms since reset, wraps */
int board_host_getc(void);                   /* next host UART byte, or -1 */
void board_host_write(const uint8_t *b, size_t n);
int board_can_recv(uint16_t *id, uint8_t *data, uint8_t *dlc); /* 1 if a frame was taken */
void board_can_send(uint16_t id, const uint8_t *data, uint8_t dlc);
void board_servo_pulse(uint8_t channel, uint16_t us); /* 0 = no pulses (a hobby servo goes limp) */
int board_estop_pressed(void);
int board_has_feedback(void);                /* 1: measured values arrive on the sensor link */
int board_io_getc(void);                     /* the sensor link (QEMU: measured values from hil_sim) */
void board_io_write(const uint8_t *b, size_t n);
void board_idle(void); /* nothing to do: sleep until the next interrupt (a byte, the ms tick) */
/* two storage slots of >= FW_STORE_RECORD bytes (a flash page each): read (0: none), erase + program */
int board_storage_read(uint8_t slot, uint8_t *buf, uint16_t n);
void board_storage_write(uint8_t slot, const uint8_t *buf, uint16_t n);

#endif
