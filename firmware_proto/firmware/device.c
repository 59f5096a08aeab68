/* The bridge and its three servos: firmware_proto/device.py's ControlTableDevice in C.
 *
 * Every rule is device.py's, in the same order, so both answer a request with the same bytes and
 * leave the same tables: access (R, RW, EEPROM only with torque off), static ranges from the
 * generated tables, the live limits (goal within min/max_position_limit, |goal_velocity| <=
 * velocity_limit, |goal_pwm| <= pwm_limit, no duplicate id, no torque while the e-stop is latched),
 * status_return_level, the REG_WRITE / ACTION pair, reboot and factory reset, the e-stop latch, the
 * watchdog, and the status word. A goal outside the limits is refused before it reaches the servo
 * output: fw_hal.servo_goal only ever sees accepted values. The write path is writes.c. */
#include "fw_internal.h"

int64_t fw_get(const fw_device *d, int u, uint8_t addr)
{
    const fw_field *f = &fw_fields[u][field_at(u, addr)];
    return decode(d->units[u].mem + f->addr, f->size, f->flags & FW_SIGNED);
}

void fw_set_internal(fw_device *d, int u, uint8_t addr, const uint8_t *bytes, uint8_t n)
{
    for (uint8_t k = 0; k < n && addr + k < fw_table_size[u]; k++)
        d->units[u].mem[addr + k] = bytes[k];
}

int fw_unit_of(const fw_device *d, uint8_t id)
{
    for (int u = 0; u < FW_NUM_UNITS; u++)
        if (d->units[u].key == id)
            return u;
    return -1;
}

uint16_t fw_status_word(const fw_device *d)
{
    uint16_t bits = FW_SW_READY;
    int all_on = 1, moving = 0, hw = 0;
    for (int u = 0; u < FW_BRIDGE_UNIT; u++) {
        const uint8_t *m = d->units[u].mem;
        all_on &= m[FW_S_TORQUE_ENABLE] != 0;
        moving |= m[FW_S_MOVING] != 0;
        hw |= m[FW_S_HARDWARE_ERROR_STATUS] != 0;
    }
    if (all_on)
        bits |= FW_SW_TORQUE_ON;
    if (moving)
        bits |= FW_SW_MOVING;
    if (estop_latched(d))
        bits |= FW_SW_ESTOP;
    if (d->watchdog_flag)
        bits |= FW_SW_WATCHDOG;
    if (hw)
        bits |= FW_SW_HW_ERROR;
    if (d->limit_reject_flag)
        bits |= FW_SW_LIMIT_REJECT;
    const uint8_t *b = d->units[FW_BRIDGE_UNIT].mem + FW_B_STATUS_WORD;
    uint16_t stored = (uint16_t)(b[0] | (b[1] << 8));
    return (uint16_t)((stored & ~FW_SW_DEVICE_MANAGED & 0xFFFFu) | bits);
}

/* ------------------------------------------------------------------ replies */

uint8_t fw_error_byte(const fw_device *d, int u, uint8_t code)
{
    int alert = is_bridge(u) ? (estop_latched(d) || d->watchdog_flag)
                             : d->units[u].mem[FW_S_HARDWARE_ERROR_STATUS] != 0;
    return (uint8_t)(code | (alert ? FW_ALERT_BIT : 0));
}

void fw_emit(fw_device *d, const uint8_t *b, size_t n)
{
    if (!d->capture && d->hal.uart_write)
        d->hal.uart_write(d->hal.ctx, b, n);
}

/* A status packet from unit u, unless its status_return_level is below `level`; mute: built, not sent. */
static void reply(fw_device *d, int u, uint8_t code, const uint8_t *data, uint32_t n, int level, int mute)
{
    if (!is_bridge(u) && d->units[u].mem[FW_S_STATUS_RETURN_LEVEL] < level)
        return;
    uint8_t err = fw_error_byte(d, u, code);
    if (mute)
        return;
    if (d->capture && !d->cap_got) {
        d->cap_got = 1, d->cap_err = err, d->cap_len = (uint8_t)(n > 255 ? 255 : n);
        for (uint32_t k = 0; k < n && k < 4; k++)
            d->cap_data[k] = data[k];
    }
    uint8_t *t = d->tx;
    uint32_t m = 7;
    t[0] = 0xFF, t[1] = 0xFF, t[2] = 0xFD, t[3] = 0x00, t[4] = d->units[u].key;
    t[m++] = FW_INS_STATUS;
    t[m++] = err;
    for (uint32_t k = 0; k < n; k++) {
        t[m++] = data[k];
        if (m >= 10 && t[m - 3] == 0xFF && t[m - 2] == 0xFF && t[m - 1] == 0xFD)
            t[m++] = 0xFD; /* stuffing: a header never appears inside a body */
    }
    uint32_t length = m - 7 + 2;
    t[5] = (uint8_t)length, t[6] = (uint8_t)(length >> 8);
    uint16_t crc = fw_crc16(0, t, m);
    t[m++] = (uint8_t)crc, t[m++] = (uint8_t)(crc >> 8);
    fw_emit(d, t, m);
}

void fw_read_bytes(fw_device *d, int u, uint32_t addr, uint32_t n)
{
    uint8_t *m = d->units[u].mem;
    uint32_t rt = is_bridge(u) ? FW_B_REALTIME_TICK : FW_S_REALTIME_TICK;
    if (addr < rt + 2 && addr + n > rt)
        put_le(m + rt, 2, d->now_ms & 0x7FFFu);
    if (is_bridge(u) && addr < FW_B_STATUS_WORD + 2 && addr + n > FW_B_STATUS_WORD)
        put_le(m + FW_B_STATUS_WORD, 2, fw_status_word(d));
}

void fw_read_reply(fw_device *d, int u, uint32_t addr, uint32_t n, int mute)
{
    if (addr + n > fw_table_size[u]) {
        reply(d, u, FW_ERR_ACCESS, 0, 0, 1, mute);
        return;
    }
    fw_read_bytes(d, u, addr, n);
    reply(d, u, FW_ERR_NONE, d->units[u].mem + addr, n, 1, mute);
}

static void ping_reply(fw_device *d, int u)
{
    const uint8_t *m = d->units[u].mem;
    uint8_t data[3] = {m[0], m[1], m[6]}; /* model_number, firmware_version */
    reply(d, u, FW_ERR_NONE, data, 3, 0, 0);
}

/* ------------------------------------------------------------------ reboot */

static void reboot(fw_device *d, int u, int keep_eeprom)
{
    fw_unit *un = &d->units[u];
    uint8_t fresh[FW_MAX_TABLE_SIZE];
    uint32_t size = fw_table_size[u];
    for (uint32_t a = 0; a < size; a++)
        fresh[a] = fw_defaults[u][a];
    int was_on = !is_bridge(u) && un->mem[FW_S_TORQUE_ENABLE];
    if (keep_eeprom && !is_bridge(u))
        for (uint32_t a = 0; a < FW_S_TORQUE_ENABLE; a++)
            fresh[a] = un->mem[a];
    for (int k = 0; k < fw_num_fields[u]; k++) { /* measured values belong to the world: kept */
        const fw_field *f = &fw_fields[u][k];
        if (f->flags & FW_MEASURED)
            for (uint8_t b = 0; b < f->size; b++)
                fresh[f->addr + b] = un->mem[f->addr + b];
    }
    if (!is_bridge(u)) {
        int64_t pos = fw_get(d, u, FW_S_PRESENT_POSITION);
        int64_t lo = fw_get(d, u, FW_S_MIN_POSITION_LIMIT), hi = fw_get(d, u, FW_S_MAX_POSITION_LIMIT);
        int64_t g = pos > lo ? pos : lo;
        put_le(fresh + FW_S_GOAL_POSITION, 4, g < hi ? g : hi);
    }
    for (uint32_t a = 0; a < size; a++)
        un->mem[a] = fresh[a];
    un->pending = 0;
    if (is_bridge(u))
        d->watchdog_flag = 0, d->limit_reject_flag = 0;
    uint8_t id = un->mem[is_bridge(u) ? FW_B_ID : FW_S_ID];
    if (id != un->key && fw_unit_of(d, id) < 0) {
        un->key = un->next_key = id;
        fw_move_last(d, u);
    }
    if (was_on)
        fw_hook_torque(d, un->key, 0);
    if (is_bridge(u) && d->hal.estop_changed)
        d->hal.estop_changed(d->hal.ctx, 0);
    if (d->hal.rebooted)
        d->hal.rebooted(d->hal.ctx, un->key);
}

/* ------------------------------------------------------------------ instructions */

static uint16_t u16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }

static void unknown(fw_device *d, uint8_t id)
{
    int u = fw_unit_of(d, id);
    if (u >= 0)
        reply(d, u, FW_ERR_INSTRUCTION, 0, 0, 0, 0);
}

static void handle_one(fw_device *d, int u, uint8_t ins, const uint8_t *p, uint32_t pl, int mute)
{
    fw_unit *un = &d->units[u];
    switch (ins) {
    case FW_INS_READ:
        fw_read_reply(d, u, u16(p), u16(p + 2), mute);
        return;
    case FW_INS_REG_WRITE: {
        wr w = {p + 2, u16(p), pl - 2};
        uint8_t idx[64];
        uint32_t cnt;
        uint8_t code = fw_check_write(d, u, &w, idx, &cnt);
        if (code) {
            reply(d, u, code, 0, 0, 2, mute);
            return;
        }
        un->pending = 1, un->pend_addr = (uint8_t)w.addr, un->pend_len = (uint8_t)w.n;
        for (uint32_t k = 0; k < w.n; k++)
            un->pend_data[k] = w.data[k];
        if (!is_bridge(u))
            un->mem[FW_S_REGISTERED_INSTRUCTION] = 1;
        reply(d, u, FW_ERR_NONE, 0, 0, 2, mute);
        return;
    }
    case FW_INS_WRITE: {
        wr w = {p + 2, u16(p), pl - 2};
        uint8_t code = fw_try_write(d, u, &w);
        fw_store_flush(d); /* before the reply: an OK means stored */
        reply(d, u, code, 0, 0, 2, mute);
        return;
    }
    case FW_INS_ACTION: {
        if (!un->pending) {
            reply(d, u, FW_ERR_INSTRUCTION, 0, 0, 2, mute);
            return;
        }
        un->pending = 0;
        if (!is_bridge(u))
            un->mem[FW_S_REGISTERED_INSTRUCTION] = 0;
        wr w = {un->pend_data, un->pend_addr, un->pend_len};
        uint8_t code = fw_try_write(d, u, &w);
        fw_store_flush(d);
        reply(d, u, code, 0, 0, 2, mute);
        return;
    }
    case FW_INS_REBOOT:
        reply(d, u, FW_ERR_NONE, 0, 0, 2, mute);
        reboot(d, u, 1);
        return;
    case FW_INS_FACTORY_RESET: {
        uint8_t opt = p[0];
        if (opt != 0x01 && opt != 0x02 && opt != 0xFF) {
            reply(d, u, FW_ERR_DATA_RANGE, 0, 0, 2, mute);
            return;
        }
        if (!is_bridge(u) && un->mem[FW_S_TORQUE_ENABLE]) {
            reply(d, u, FW_ERR_ACCESS, 0, 0, 2, mute);
            return;
        }
        uint8_t id = un->mem[FW_S_ID], baud = un->mem[FW_S_BAUD_RATE]; /* bridge id is at 7 too */
        if (!is_bridge(u)) { /* stored before the reply, as a WRITE is */
            uint8_t *m = un->mem, keep[FW_S_TORQUE_ENABLE];
            for (uint32_t a = 0; a < FW_S_TORQUE_ENABLE; a++)
                keep[a] = m[a], m[a] = fw_defaults[u][a];
            if (opt != 0xFF)
                m[FW_S_ID] = id;
            if (opt == 0x02)
                m[FW_S_BAUD_RATE] = baud;
            d->store_dirty = 1;
            fw_store_flush(d);
            for (uint32_t a = 0; a < FW_S_TORQUE_ENABLE; a++)
                m[a] = keep[a];
        }
        reply(d, u, FW_ERR_NONE, 0, 0, 2, mute);
        reboot(d, u, 0);
        if (opt != 0xFF)
            un->mem[FW_S_ID] = id;
        if (opt == 0x02 && !is_bridge(u))
            un->mem[FW_S_BAUD_RATE] = baud;
        return;
    }
    default:
        return;
    }
}

/* READ, WRITE, REG_WRITE, ACTION, REBOOT, FACTORY_RESET: one id, or every id in order (no replies) */
static void addressed(fw_device *d, uint8_t id, uint8_t ins, const uint8_t *p, uint32_t pl)
{
    if (id != FW_BROADCAST_ID) {
        int u = fw_unit_of(d, id);
        if (u >= 0)
            handle_one(d, u, ins, p, pl, 0);
        return;
    }
    int order[FW_NUM_UNITS];
    for (int u = 0; u < FW_NUM_UNITS; u++) { /* sorted by the id each answers to */
        int k = u;
        while (k > 0 && d->units[order[k - 1]].key > d->units[u].key) {
            order[k] = order[k - 1];
            k--;
        }
        order[k] = u;
    }
    for (int k = 0; k < FW_NUM_UNITS; k++)
        handle_one(d, order[k], ins, p, pl, 1);
}

static void ping(fw_device *d, uint8_t id)
{
    if (id != FW_BROADCAST_ID) {
        int u = fw_unit_of(d, id);
        if (u >= 0)
            ping_reply(d, u);
        return;
    }
    for (uint32_t key = 0; key < 256; key++) {
        int u = fw_unit_of(d, (uint8_t)key);
        if (u >= 0)
            ping_reply(d, u);
    }
}

static void sync_write(fw_device *d, const uint8_t *p, uint32_t pl)
{
    uint32_t addr = u16(p), len = u16(p + 2), step = len + 1;
    uint8_t done = 0;
    /* device.py parses the entries into a dict: an id keeps its first place and its last data */
    for (uint32_t k = 4; k < pl; k += step) {
        int u = fw_unit_of(d, p[k]);
        if (u < 0 || (done >> u) & 1)
            continue;
        done |= (uint8_t)(1u << u);
        uint32_t last = k;
        for (uint32_t j = k + step; j < pl; j += step)
            if (p[j] == p[k])
                last = j;
        wr w = {p + last + 1, addr, len};
        fw_try_write(d, u, &w);
    }
}

void fw_handle_body(fw_device *d, uint8_t id, const uint8_t *body, uint16_t n)
{
    uint8_t ins = body[0];
    const uint8_t *p = body + 1;
    uint32_t pl = (uint32_t)n - 1;
    switch (ins) {
    case FW_INS_SYNC_WRITE:
        if (pl >= 4 && (pl - 4) % ((uint32_t)u16(p + 2) + 1) == 0)
            sync_write(d, p, pl);
        else
            unknown(d, id);
        break;
    case FW_INS_PING:
        pl == 0 ? ping(d, id) : unknown(d, id);
        break;
    case FW_INS_READ:
        pl == 4 ? addressed(d, id, ins, p, pl) : unknown(d, id);
        break;
    case FW_INS_WRITE:
    case FW_INS_REG_WRITE:
        pl >= 2 ? addressed(d, id, ins, p, pl) : unknown(d, id);
        break;
    case FW_INS_ACTION:
    case FW_INS_REBOOT:
        pl == 0 ? addressed(d, id, ins, p, pl) : unknown(d, id);
        break;
    case FW_INS_FACTORY_RESET:
        if (pl != 1)
            unknown(d, id);
        else if (!(id == FW_BROADCAST_ID && p[0] == 0xFF)) /* broadcast "reset all": ignored, as on X-series */
            addressed(d, id, ins, p, pl);
        break;
    case FW_INS_SYNC_READ:
        pl >= 4 ? fw_job_start(d, ins, p, pl) : unknown(d, id);
        break;
    case FW_INS_FAST_SYNC_READ:
        pl >= 4 ? fw_job_start(d, ins, p, pl) : unknown(d, id);
        break;
    case FW_INS_BULK_READ:
        pl % 5 == 0 ? fw_job_start(d, ins, p, pl) : unknown(d, id);
        break;
    case FW_INS_BULK_WRITE:
        fw_bulk_write_ok(p, pl) ? fw_job_start(d, ins, p, pl) : unknown(d, id);
        break;
    default:
        unknown(d, id);
    }
    if (!d->job) /* else fw_poll ends the packet once the job is done */
        fw_after_packet(d);
}

/* ------------------------------------------------------------------ board side */

void fw_init(fw_device *d, const fw_hal *hal, uint32_t now_ms)
{
    static const uint8_t keys[FW_NUM_UNITS] = FW_DEFAULT_KEYS;
    uint8_t *raw = (uint8_t *)d;
    for (size_t k = 0; k < sizeof *d; k++)
        raw[k] = 0;
    if (hal)
        d->hal = *hal;
    for (int u = 0; u < FW_NUM_UNITS; u++) {
        fw_unit *un = &d->units[u];
        for (uint32_t a = 0; a < fw_table_size[u]; a++)
            un->mem[a] = fw_defaults[u][a];
        un->key = un->next_key = keys[u];
        d->order[u] = (uint8_t)u;
    }
    if (fw_store_load(d)) /* the stored ids, where they do not collide (a collision keeps the default) */
        for (int u = 0; u < FW_BRIDGE_UNIT; u++) {
            uint8_t id = d->units[u].mem[FW_S_ID];
            if (fw_unit_of(d, id) < 0)
                d->units[u].key = d->units[u].next_key = id;
            /* the power-on goal within the stored limits, as a reboot leaves it */
            int64_t g = fw_get(d, u, FW_S_GOAL_POSITION), lo = fw_get(d, u, FW_S_MIN_POSITION_LIMIT),
                    hi = fw_get(d, u, FW_S_MAX_POSITION_LIMIT);
            put_le(d->units[u].mem + FW_S_GOAL_POSITION, 4, g < lo ? lo : g > hi ? hi : g);
        }
    d->now_ms = d->last_rx_ms = d->feed_ms = now_ms;
    fw_can_init(d, FW_CAN_DEFAULT_NODE);
}

void fw_tick(fw_device *d, uint32_t now_ms)
{
    uint32_t timeout = (uint32_t)fw_get(d, FW_BRIDGE_UNIT, FW_B_WATCHDOG_TIMEOUT);
    if (timeout == 0 || (uint32_t)(now_ms - d->last_rx_ms) <= timeout)
        return;
    int any = 0;
    for (int u = 0; u < FW_BRIDGE_UNIT; u++)
        any |= d->units[u].mem[FW_S_TORQUE_ENABLE] != 0;
    if (!any)
        return;
    fw_all_torque_off(d);
    d->watchdog_flag = 1;
    if (d->hal.watchdog)
        d->hal.watchdog(d->hal.ctx);
}

void fw_estop_input(fw_device *d)
{
    static const uint8_t one = 1;
    if (estop_latched(d))
        return;
    const fw_field *f = &fw_fields[FW_BRIDGE_UNIT][field_at(FW_BRIDGE_UNIT, FW_B_ESTOP)];
    fw_apply(d, FW_BRIDGE_UNIT, f, &one);
}
