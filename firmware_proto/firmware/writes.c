/* The write path of the device: layout, access / range / limit checks, applying a write with its side
 * effects (counters, e-stop latch, torque, renumbering, hooks), as device.py's write path does it, in the
 * same order. A goal reaches fw_hal.servo_goal only from fw_apply, after fw_check_write accepted it. */
#include "fw_internal.h"

void fw_hook_torque(fw_device *d, uint8_t id, uint8_t on)
{
    if (d->hal.servo_torque)
        d->hal.servo_torque(d->hal.ctx, id, on);
}

void fw_all_torque_off(fw_device *d)
{
    for (int k = 0; k < FW_NUM_UNITS; k++) {
        int u = d->order[k];
        if (!is_bridge(u) && d->units[u].mem[FW_S_TORQUE_ENABLE]) {
            d->units[u].mem[FW_S_TORQUE_ENABLE] = 0;
            fw_hook_torque(d, d->units[u].key, 0);
        }
    }
}

static void count(fw_device *d, uint32_t addr)
{
    uint8_t *p = d->units[FW_BRIDGE_UNIT].mem + addr;
    put_le(p, 4, (int64_t)(uint32_t)(decode(p, 4, 0) + 1));
}

/* ------------------------------------------------------------------ writes */

/* The fields a write covers, in order (idx), or the status error its layout earns. */
static uint8_t layout(int u, const wr *w, uint8_t *idx, uint32_t *cnt)
{
    uint32_t end = w->addr + w->n;
    if (!w->n || end > fw_table_size[u])
        return FW_ERR_ACCESS;
    uint32_t a = w->addr, c = 0;
    while (a < end) {
        int k = field_at(u, a);
        if (k < 0)
            return FW_ERR_ACCESS;
        const fw_field *f = &fw_fields[u][k];
        if (f->addr != a || (uint32_t)f->addr + f->size > end)
            return FW_ERR_DATA_LENGTH;
        idx[c++] = (uint8_t)k;
        a = (uint32_t)f->addr + f->size;
    }
    *cnt = c;
    return FW_ERR_NONE;
}

static int covers(const wr *w, uint32_t addr) { return w->addr <= addr && addr < w->addr + w->n; }

/* the field at addr after the write: the write's value if it covers it, else the table's */
static int64_t after(const fw_device *d, int u, const wr *w, uint8_t addr)
{
    const fw_field *f = &fw_fields[u][field_at(u, addr)];
    const uint8_t *p = covers(w, addr) ? w->data + (addr - w->addr) : d->units[u].mem + addr;
    return decode(p, f->size, f->flags & FW_SIGNED);
}

int fw_in_range(const fw_field *f, int64_t v)
{
    if (f->flags & FW_ASCII)
        return 1;
    if (f->flags & FW_CHOICE)
        return v == (int64_t)f->min;
    if (f->flags & FW_SIGNED)
        return (int64_t)(int32_t)f->min <= v && v <= (int64_t)(int32_t)f->max;
    return (int64_t)f->min <= v && v <= (int64_t)f->max;
}

static int64_t abs64(int64_t v) { return v < 0 ? -v : v; }

uint8_t fw_check_write(const fw_device *d, int u, const wr *w, uint8_t *idx, uint32_t *cnt)
{
    uint8_t code = layout(u, w, idx, cnt);
    if (code)
        return code;
    const uint8_t *m = d->units[u].mem;
    int torque_on = !is_bridge(u) && m[FW_S_TORQUE_ENABLE];
    for (uint32_t k = 0; k < *cnt; k++) {
        const fw_field *f = &fw_fields[u][idx[k]];
        uint8_t acc = f->flags & FW_ACCESS_MASK;
        if (acc == FW_R)
            return FW_ERR_ACCESS;
        if (acc == FW_EEPROM && torque_on)
            return FW_ERR_ACCESS;
        if (!fw_in_range(f, decode(w->data + (f->addr - w->addr), f->size, f->flags & FW_SIGNED)))
            return FW_ERR_DATA_RANGE;
    }
    if (is_bridge(u))
        return FW_ERR_NONE;
    if ((covers(w, FW_S_MIN_POSITION_LIMIT) || covers(w, FW_S_MAX_POSITION_LIMIT))
        && after(d, u, w, FW_S_MIN_POSITION_LIMIT) > after(d, u, w, FW_S_MAX_POSITION_LIMIT))
        return FW_ERR_DATA_LIMIT;
    if (covers(w, FW_S_GOAL_POSITION)) {
        int64_t g = after(d, u, w, FW_S_GOAL_POSITION);
        if (g < after(d, u, w, FW_S_MIN_POSITION_LIMIT) || g > after(d, u, w, FW_S_MAX_POSITION_LIMIT))
            return FW_ERR_DATA_LIMIT;
    }
    if (covers(w, FW_S_GOAL_VELOCITY)
        && abs64(after(d, u, w, FW_S_GOAL_VELOCITY)) > after(d, u, w, FW_S_VELOCITY_LIMIT))
        return FW_ERR_DATA_LIMIT;
    if (covers(w, FW_S_GOAL_PWM) && abs64(after(d, u, w, FW_S_GOAL_PWM)) > after(d, u, w, FW_S_PWM_LIMIT))
        return FW_ERR_DATA_LIMIT;
    if (covers(w, FW_S_ID)) {
        uint8_t id = w->data[FW_S_ID - w->addr];
        if (id != m[FW_S_ID] && fw_unit_of(d, id) >= 0)
            return FW_ERR_DATA_RANGE;
    }
    if (covers(w, FW_S_TORQUE_ENABLE) && w->data[FW_S_TORQUE_ENABLE - w->addr] == 1 && estop_latched(d))
        return FW_ERR_RESULT_FAIL;
    return FW_ERR_NONE;
}

/* device.py queues a renumbering and applies it after the packet; replay that queue as it comes */
static void rekey(fw_device *d, uint8_t old, uint8_t id)
{
    int found = -1;
    for (int u = 0; u < FW_NUM_UNITS; u++) {
        if (d->units[u].next_key == id)
            return;
        if (d->units[u].next_key == old)
            found = u;
    }
    if (found >= 0) {
        d->units[found].next_key = id;
        d->moved[d->n_moved++] = (uint8_t)found;
    }
}

void fw_move_last(fw_device *d, int u)
{
    int k = 0;
    while (d->order[k] != u)
        k++;
    for (; k + 1 < FW_NUM_UNITS; k++)
        d->order[k] = d->order[k + 1];
    d->order[FW_NUM_UNITS - 1] = (uint8_t)u;
}

void fw_after_packet(fw_device *d)
{
    for (int k = 0; k < d->n_moved; k++)
        fw_move_last(d, d->moved[k]);
    d->n_moved = 0;
    for (int u = 0; u < FW_NUM_UNITS; u++)
        d->units[u].key = d->units[u].next_key;
    fw_store_flush(d);
}

void fw_apply(fw_device *d, int u, const fw_field *f, const uint8_t *src)
{
    fw_unit *un = &d->units[u];
    int sgn = f->flags & FW_SIGNED;
    int64_t old = decode(un->mem + f->addr, f->size, sgn), v = decode(src, f->size, sgn);
    for (uint8_t k = 0; k < f->size; k++)
        un->mem[f->addr + k] = src[k];
    if (!is_bridge(u) && f->addr == FW_S_ID && v != un->key)
        rekey(d, un->key, (uint8_t)v);
    if (is_bridge(u)) {
        if (f->addr == FW_B_ESTOP && v == 1)
            fw_all_torque_off(d);
        if (f->addr == FW_B_ESTOP && v != old && d->hal.estop_changed)
            d->hal.estop_changed(d->hal.ctx, v != 0);
    } else {
        if (f->addr == FW_S_GOAL_POSITION) {
            count(d, FW_B_SETPOINTS_ACCEPTED);
            d->limit_reject_flag = 0;
            if (d->hal.servo_goal)
                d->hal.servo_goal(d->hal.ctx, un->key, (int32_t)v);
        }
        if (f->addr == FW_S_TORQUE_ENABLE) {
            if (v)
                d->watchdog_flag = 0;
            if (v != old)
                fw_hook_torque(d, un->key, (uint8_t)(v != 0));
        }
        if ((f->flags & FW_ACCESS_MASK) == FW_EEPROM && v != old)
            d->store_dirty = 1; /* written before the reply (fw_store_flush), only when it changed */
    }
    if (d->hal.field_written)
        d->hal.field_written(d->hal.ctx, un->key, f->addr, (int32_t)v);
}

uint8_t fw_try_write(fw_device *d, int u, const wr *w)
{
    uint8_t idx[64];
    uint32_t cnt = 0;
    uint8_t code = fw_check_write(d, u, w, idx, &cnt);
    if (code) {
        if (!is_bridge(u) && w->addr >= FW_S_GOAL_POSITION && w->addr < FW_S_GOAL_POSITION + 4) {
            count(d, FW_B_SETPOINTS_REJECTED);
            d->limit_reject_flag = 1;
        }
        return code;
    }
    for (uint32_t k = 0; k < cnt; k++) {
        const fw_field *f = &fw_fields[u][idx[k]];
        fw_apply(d, u, f, w->data + (f->addr - w->addr));
    }
    return FW_ERR_NONE;
}
