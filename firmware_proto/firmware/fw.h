/* cal-robot bridge firmware: the device of firmware_proto/device.py (and can_device.py) in C99.
 *
 * Freestanding core: no heap, no libc, fixed buffers, integer maths only. The board calls
 * fw_init once, then from its one loop: fw_feed with the UART bytes received, fw_can_handle with
 * each CAN frame, fw_tick / fw_can_poll with the millisecond clock. Everything the device does to
 * the world goes through the fw_hal callbacks (any may be NULL). */
#ifndef FW_H
#define FW_H

#include <stddef.h>
#include <stdint.h>

#include "fw_tables.h"

/* A pending candidate never exceeds 7 + FW_MAX_LENGTH bytes, so this leaves >= 69 free per step. */
#define FW_RX_BUF 1100u
/* "CAL1", seq u32, the three servos' EEPROM areas (64 bytes each), CRC-16 */
#define FW_STORE_RECORD (10u + (FW_NUM_UNITS - 1u) * FW_S_TORQUE_ENABLE)
#define FW_TX_BUF 300u /* one status packet: 11 + a 204-byte read (the bridge table) stuffed (+1 FD per FF FF FD) */

typedef struct {
    void (*uart_write)(void *ctx, const uint8_t *bytes, size_t n);
    void (*can_send)(void *ctx, uint16_t id, const uint8_t *data, uint8_t dlc);
    void (*servo_goal)(void *ctx, uint8_t id, int32_t ticks); /* servo pulse output (pen: id 3) */
    void (*servo_torque)(void *ctx, uint8_t id, uint8_t enabled);
    void (*estop_changed)(void *ctx, uint8_t latched);
    void (*rebooted)(void *ctx, uint8_t id);
    void (*field_written)(void *ctx, uint8_t id, uint8_t addr, int32_t value); /* every applied field */
    void (*watchdog)(void *ctx);
    /* persistent storage (store.c): two slots of at least FW_STORE_RECORD bytes (a flash page each on an
     * MCU). read: fill buf from the slot, 0 if it cannot; write: erase the slot, then program buf */
    int (*storage_read)(void *ctx, uint8_t slot, uint8_t *buf, uint16_t n);
    void (*storage_write)(void *ctx, uint8_t slot, const uint8_t *buf, uint16_t n);
    void *ctx;
} fw_hal;

typedef struct {
    uint8_t key;      /* the id this unit answers to (may differ from its id byte, as in device.py) */
    uint8_t next_key; /* a renumbering decided during the current packet, applied after it */
    uint8_t pending;  /* a REG_WRITE waits for ACTION */
    uint8_t pend_addr;
    uint8_t pend_len;
    uint8_t pend_data[FW_MAX_TABLE_SIZE];
    uint8_t mem[FW_MAX_TABLE_SIZE];
} fw_unit;

typedef struct {
    int16_t last_seq; /* -1: no setpoint yet */
    uint8_t seq_gaps;
    uint8_t hb_counter;
    uint8_t hb_armed; /* next_hb holds a time */
    uint32_t next_hb;
    uint16_t last_word;
    uint8_t node;
    uint8_t last_hw[256]; /* hardware_error_status last reported, by servo id */
} fw_can;

typedef struct {
    fw_unit units[FW_NUM_UNITS];
    uint8_t order[FW_NUM_UNITS]; /* device.py's dict order of units (a renumbered unit moves last) */
    uint8_t moved[FW_NUM_UNITS]; /* units renumbered during the current packet, in order */
    uint8_t n_moved;
    uint8_t watchdog_flag;     /* bridge internal: tripped since torque was last enabled */
    uint8_t limit_reject_flag; /* bridge internal: the latest goal write was refused */
    uint32_t now_ms;           /* time of the latest host packet (realtime_tick) */
    uint32_t last_rx_ms;       /* time of the latest host instruction (watchdog) */
    uint32_t feed_ms;
    uint32_t packets_handled;
    /* stream decoder */
    uint8_t rx[FW_RX_BUF];
    uint16_t rx_n;
    uint16_t rx_acc;     /* rx[:rx_acc] ended the last CRC-valid frame */
    uint16_t rx_scanned; /* the candidate at rx[0] was searched for a second header up to here */
    uint16_t rx_crc_n;   /* rx_crc is the CRC of rx[:rx_crc_n] (kept per byte, so a frame's end costs O(1)) */
    uint16_t rx_crc;
    uint16_t rx_ff_n;    /* rx[7:rx_ff_n] searched for FF FF FD (stuffing to undo); found: rx_stuffed */
    uint8_t rx_stuffed;
    /* a multi-reply or multi-write instruction in progress (jobs.c): one bounded step per fw_poll, so
     * no call handles more than one status packet or a few writes; its parameters are in body[] */
    uint8_t job;      /* the instruction, 0: none */
    uint8_t job_phase;
    uint8_t job_cnt;  /* FAST SYNC READ: units answering */
    uint8_t job_units[FW_NUM_UNITS];
    uint16_t job_pl, job_k, job_addr, job_len, job_off, job_crc;
    uint8_t body[FW_MAX_LENGTH];
    uint8_t tx[FW_TX_BUF];
    /* the first status packet of a transaction, for the CAN side (it reads replies, not bytes) */
    uint8_t capture;
    uint8_t cap_got;
    uint8_t cap_err;
    uint8_t cap_len;
    uint8_t cap_data[4];
    /* persistent storage (store.c) */
    uint8_t store_dirty; /* an EEPROM field changed since the record was written */
    uint8_t store_slot;  /* the slot holding the newest record */
    uint32_t store_seq;
    fw_can can;
    fw_hal hal;
} fw_device;

void fw_init(fw_device *d, const fw_hal *hal, uint32_t now_ms);
/* host bytes in any chunking; replies go to hal.uart_write. Returns the bytes taken: all of them unless
 * an instruction is in progress (fw_busy), which takes only what fits the buffer; the caller keeps the rest */
size_t fw_feed(fw_device *d, const uint8_t *data, size_t n, uint32_t now_ms);
/* one bounded step of the instruction in progress; once it is done the buffered bytes are decoded */
void fw_poll(fw_device *d);
static inline int fw_busy(const fw_device *d) { return d->job != 0; }
/* the bridge watchdog */
void fw_tick(fw_device *d, uint32_t now_ms);
/* the e-stop input of the board: latch as a host write of estop = 1 would */
void fw_estop_input(fw_device *d);

/* unit index answering to `id`, or -1 */
int fw_unit_of(const fw_device *d, uint8_t id);
/* the bridge status word as a read of address 180 would return it */
uint16_t fw_status_word(const fw_device *d);
/* read a field the way device.get does: 1..4 bytes little-endian */
int64_t fw_get(const fw_device *d, int unit, uint8_t addr);
/* measured values (present_*, moving, camera_url...), bypassing access rules: set_internal */
void fw_set_internal(fw_device *d, int unit, uint8_t addr, const uint8_t *bytes, uint8_t n);

/* CAN: one classic 11-bit data frame from the bus; replies go to hal.can_send */
void fw_can_init(fw_device *d, uint8_t node);
void fw_can_handle(fw_device *d, uint16_t id, const uint8_t *data, uint8_t dlc, uint32_t now_ms);
/* periodic frames due at now_ms: heartbeat, ERROR on a watchdog / hardware-error onset */
void fw_can_poll(fw_device *d, uint32_t now_ms);

/* low level, shared by dxl.c and device.c */
uint16_t fw_crc16(uint16_t crc, const uint8_t *data, size_t n);
void fw_handle_body(fw_device *d, uint8_t id, const uint8_t *body, uint16_t n);
void fw_after_packet(fw_device *d);
void fw_decode(fw_device *d); /* dxl.c: decode what the buffer holds */

#endif
