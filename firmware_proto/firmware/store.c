/* Persistent EEPROM fields: the three servos' EEPROM areas (bytes 0..63 each) as one CRC'd record in two
 * slots (a flash page each on an MCU), written alternately.
 *
 * Record: "CAL1", seq u32 LE, the 192 data bytes, CRC-16 (the DYNAMIXEL one) over all before it. At boot
 * the valid record with the newest seq is loaded; a torn write (power lost while a slot is erased or
 * programmed) leaves that slot invalid, so the other slot's older record is loaded, or the defaults when
 * there is none. A record is valid only when its CRC holds and every field it carries is one a host
 * could have written: read-only fields equal this build's, writable ones within their ranges,
 * min <= max position limit (a record from a build with other tables or limits is not applied).
 * Written on change only: an EEPROM field whose bytes changed (possible only with that servo's torque
 * off) or a factory reset marks the record dirty, and it is written before the status reply, so an OK
 * means stored, and at the end of every packet (SYNC / BULK WRITE, broadcasts). */
#include "fw_internal.h"

static const char MAGIC[4] = {'C', 'A', 'L', '1'};
#define AREA FW_S_TORQUE_ENABLE /* a servo's EEPROM area: bytes 0 .. 63 */

static uint32_t le32(const uint8_t *p)
{
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

static int fields_ok(int u, const uint8_t *m)
{
    for (int k = 0; k < fw_num_fields[u]; k++) {
        const fw_field *f = &fw_fields[u][k];
        if (f->addr + f->size > AREA)
            continue;
        if ((f->flags & FW_ACCESS_MASK) == FW_R) {
            for (uint8_t b = 0; b < f->size; b++)
                if (m[f->addr + b] != fw_defaults[u][f->addr + b])
                    return 0;
        } else if (!fw_in_range(f, decode(m + f->addr, f->size, f->flags & FW_SIGNED))) {
            return 0;
        }
    }
    return decode(m + FW_S_MIN_POSITION_LIMIT, 4, 1) <= decode(m + FW_S_MAX_POSITION_LIMIT, 4, 1);
}

/* 1 if r holds a valid record */
static int valid(const uint8_t *r)
{
    for (int k = 0; k < 4; k++)
        if (r[k] != MAGIC[k])
            return 0;
    uint16_t crc = (uint16_t)(r[FW_STORE_RECORD - 2] | r[FW_STORE_RECORD - 1] << 8);
    if (fw_crc16(0, r, FW_STORE_RECORD - 2) != crc)
        return 0;
    for (int u = 0; u < FW_BRIDGE_UNIT; u++)
        if (!fields_ok(u, r + 8u + (uint32_t)u * AREA))
            return 0;
    return 1;
}

int fw_store_load(fw_device *d)
{
    uint8_t r[FW_STORE_RECORD];
    int best = -1;
    uint32_t best_seq = 0;
    if (!d->hal.storage_read)
        return 0;
    for (uint8_t s = 0; s < 2; s++) {
        if (!d->hal.storage_read(d->hal.ctx, s, r, FW_STORE_RECORD) || !valid(r))
            continue;
        uint32_t seq = le32(r + 4);
        if (best < 0 || (int32_t)(seq - best_seq) > 0)
            best = s, best_seq = seq;
    }
    d->store_slot = (uint8_t)(best < 0 ? 1 : best); /* the next write goes to the other slot */
    d->store_seq = best_seq;
    if (best < 0)
        return 0;
    d->hal.storage_read(d->hal.ctx, (uint8_t)best, r, FW_STORE_RECORD);
    for (int u = 0; u < FW_BRIDGE_UNIT; u++)
        for (uint32_t a = 0; a < AREA; a++)
            d->units[u].mem[a] = r[8u + (uint32_t)u * AREA + a];
    return 1;
}

void fw_store_flush(fw_device *d)
{
    if (!d->store_dirty)
        return;
    d->store_dirty = 0;
    if (!d->hal.storage_write)
        return;
    uint8_t r[FW_STORE_RECORD];
    for (int k = 0; k < 4; k++)
        r[k] = (uint8_t)MAGIC[k];
    uint32_t seq = d->store_seq + 1;
    put_le(r + 4, 4, seq);
    for (int u = 0; u < FW_BRIDGE_UNIT; u++)
        for (uint32_t a = 0; a < AREA; a++)
            r[8u + (uint32_t)u * AREA + a] = d->units[u].mem[a];
    uint16_t crc = fw_crc16(0, r, FW_STORE_RECORD - 2);
    r[FW_STORE_RECORD - 2] = (uint8_t)crc, r[FW_STORE_RECORD - 1] = (uint8_t)(crc >> 8);
    uint8_t slot = (uint8_t)(d->store_slot ^ 1u);
    d->hal.storage_write(d->hal.ctx, slot, r, FW_STORE_RECORD);
    d->store_slot = slot, d->store_seq = seq;
}
