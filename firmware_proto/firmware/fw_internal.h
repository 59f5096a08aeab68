/* Internals shared by device.c (tables, replies, instructions) and writes.c (the write path). */
#ifndef FW_INTERNAL_H
#define FW_INTERNAL_H

#include "fw.h"

typedef struct {
    const uint8_t *data; /* the write's bytes, addressed from its first field */
    uint32_t addr;
    uint32_t n;
} wr;

static inline int is_bridge(int u) { return u == FW_BRIDGE_UNIT; }

static inline int field_at(int u, uint32_t a)
{
    if (a >= fw_table_size[u])
        return -1;
    return (int)(is_bridge(u) ? fw_bridge_field_at[a] : fw_servo_field_at[a]) - 1;
}

static inline int64_t decode(const uint8_t *p, uint8_t size, int sgn)
{
    uint32_t v = 0;
    for (uint8_t k = 0; k < size && k < 4; k++)
        v |= (uint32_t)p[k] << (8 * k);
    if (sgn && size < 4 && (v >> (8 * size - 1)) & 1u)
        v |= 0xFFFFFFFFu << (8 * size);
    return sgn ? (int64_t)(int32_t)v : (int64_t)v;
}

static inline void put_le(uint8_t *p, uint8_t size, int64_t v)
{
    for (uint8_t k = 0; k < size; k++)
        p[k] = (uint8_t)((uint64_t)v >> (8 * k));
}

static inline int estop_latched(const fw_device *d) { return d->units[FW_BRIDGE_UNIT].mem[FW_B_ESTOP] != 0; }

void fw_hook_torque(fw_device *d, uint8_t id, uint8_t on);
void fw_all_torque_off(fw_device *d);
/* the status error a write of w to unit u earns (0: none), and the fields it covers (idx, cnt) */
uint8_t fw_check_write(const fw_device *d, int u, const wr *w, uint8_t *idx, uint32_t *cnt);
/* check and apply a write as device.py's _try_write does (counters, hooks, renumbering) */
uint8_t fw_try_write(fw_device *d, int u, const wr *w);
void fw_apply(fw_device *d, int u, const fw_field *f, const uint8_t *src);
/* unit u moves last in the dict order (it was renumbered) */
void fw_move_last(fw_device *d, int u);

uint8_t fw_error_byte(const fw_device *d, int u, uint8_t code);
void fw_emit(fw_device *d, const uint8_t *b, size_t n);
void fw_read_bytes(fw_device *d, int u, uint32_t addr, uint32_t n); /* realtime_tick / status_word first */
void fw_read_reply(fw_device *d, int u, uint32_t addr, uint32_t n, int mute);
/* jobs.c: SYNC READ, FAST SYNC READ, BULK READ and BULK WRITE run as jobs, one bounded step per fw_poll */
int fw_bulk_write_ok(const uint8_t *p, uint32_t pl);
void fw_job_start(fw_device *d, uint8_t ins, const uint8_t *p, uint32_t pl);

static inline uint16_t fw_u16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }

int fw_in_range(const fw_field *f, int64_t v); /* the field's static range */
/* store.c: load the newest valid record into the servos' EEPROM areas (1 if one was), write if dirty */
int fw_store_load(fw_device *d);
void fw_store_flush(fw_device *d);

#endif
