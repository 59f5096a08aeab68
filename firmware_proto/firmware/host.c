/* Host build: the firmware as a shared library (firmware_proto/firmware/__init__.py loads it with ctypes).
 * UART bytes and CAN frames go to caller-provided buffers; every hook is one event callback. Not part
 * of an MCU image. */
#include "fw.h"

enum { EV_GOAL = 1, EV_TORQUE, EV_ESTOP, EV_REBOOT, EV_WRITE, EV_WATCHDOG };

typedef void (*fw_event_fn)(int kind, int id, int a, int b);

typedef struct {
    fw_device dev;
    fw_event_fn event;
    uint8_t *out;
    uint32_t cap, n; /* n counts every byte, also those past cap (the caller retries with more room) */
    uint8_t *can_out; /* records of 11 bytes: id (LE 2), dlc, data[8] */
    uint32_t can_cap, can_n;
    /* storage: two slots of FW_STORE_RECORD bytes owned by the caller (kept across instances = a power
     * cycle), or NULL; tear >= 0: the next write stops after that many bytes (power lost mid-write) */
    uint8_t *store;
    int32_t tear;
    uint32_t store_writes;
} fw_host;

static int store_read(void *ctx, uint8_t slot, uint8_t *buf, uint16_t n)
{
    fw_host *h = ctx;
    for (uint16_t k = 0; k < n; k++)
        buf[k] = h->store[slot * FW_STORE_RECORD + k];
    return 1;
}

static void store_write(void *ctx, uint8_t slot, const uint8_t *buf, uint16_t n)
{
    fw_host *h = ctx;
    uint8_t *s = h->store + slot * FW_STORE_RECORD;
    uint32_t upto = h->tear >= 0 && (uint32_t)h->tear < n ? (uint32_t)h->tear : n;
    for (uint16_t k = 0; k < FW_STORE_RECORD; k++) /* erase, as a flash page erases */
        s[k] = 0xFF;
    for (uint32_t k = 0; k < upto; k++)
        s[k] = buf[k];
    h->tear = -1;
    h->store_writes++;
}

static void uart_write(void *ctx, const uint8_t *b, size_t n)
{
    fw_host *h = ctx;
    for (size_t k = 0; k < n; k++, h->n++)
        if (h->n < h->cap)
            h->out[h->n] = b[k];
}

static void can_send(void *ctx, uint16_t id, const uint8_t *data, uint8_t dlc)
{
    fw_host *h = ctx;
    if (h->can_n < h->can_cap) {
        uint8_t *r = h->can_out + 11 * h->can_n;
        r[0] = (uint8_t)id, r[1] = (uint8_t)(id >> 8), r[2] = dlc;
        for (int k = 0; k < 8; k++)
            r[3 + k] = k < dlc ? data[k] : 0;
    }
    h->can_n++;
}

static void ev(void *ctx, int kind, int id, int a, int b)
{
    fw_host *h = ctx;
    if (h->event)
        h->event(kind, id, a, b);
}

static void on_goal(void *c, uint8_t id, int32_t t) { ev(c, EV_GOAL, id, t, 0); }
static void on_torque(void *c, uint8_t id, uint8_t on) { ev(c, EV_TORQUE, id, on, 0); }
static void on_estop(void *c, uint8_t latched) { ev(c, EV_ESTOP, 0, latched, 0); }
static void on_reboot(void *c, uint8_t id) { ev(c, EV_REBOOT, id, 0, 0); }
static void on_write(void *c, uint8_t id, uint8_t addr, int32_t v) { ev(c, EV_WRITE, id, addr, v); }
static void on_watchdog(void *c) { ev(c, EV_WATCHDOG, 0, 0, 0); }

size_t fw_host_size(void) { return sizeof(fw_host); }

size_t fw_host_store_size(void) { return 2 * FW_STORE_RECORD; }

/* store: NULL, or fw_host_store_size() bytes holding what the last instance left (all 0xFF: never written) */
void fw_host_init(fw_host *h, uint32_t now_ms, fw_event_fn event, uint8_t *store)
{
    fw_hal hal = {uart_write, can_send, on_goal, on_torque, on_estop, on_reboot, on_write, on_watchdog,
                  store ? store_read : 0, store ? store_write : 0, h};
    h->store = store, h->tear = -1, h->store_writes = 0;
    fw_init(&h->dev, &hal, now_ms);
    h->event = event;
}

void fw_host_tear_next_write(fw_host *h, int32_t after_bytes) { h->tear = after_bytes; }
uint32_t fw_host_store_writes(const fw_host *h) { return h->store_writes; }

void fw_host_set_event(fw_host *h, fw_event_fn event) { h->event = event; }

uint32_t fw_host_feed(fw_host *h, const uint8_t *data, uint32_t n, uint32_t now_ms, uint8_t *out, uint32_t cap)
{
    h->out = out, h->cap = cap, h->n = 0;
    /* the host side wants every reply of a chunk at once: run each job to its end, then feed on */
    for (uint32_t k = 0; k < n || fw_busy(&h->dev);) {
        k += (uint32_t)fw_feed(&h->dev, data + k, n - k, now_ms);
        while (fw_busy(&h->dev))
            fw_poll(&h->dev);
    }
    return h->n;
}

void fw_host_tick(fw_host *h, uint32_t now_ms) { fw_tick(&h->dev, now_ms); }

uint32_t fw_host_can(fw_host *h, int poll, uint16_t id, const uint8_t *data, uint8_t dlc, uint32_t now_ms,
                     uint8_t *out, uint32_t cap)
{
    h->can_out = out, h->can_cap = cap, h->can_n = 0;
    if (poll)
        fw_can_poll(&h->dev, now_ms);
    else
        fw_can_handle(&h->dev, id, data, dlc, now_ms);
    return h->can_n;
}

void fw_host_can_node(fw_host *h, uint8_t node) { fw_can_init(&h->dev, node); }

/* state for the Python side: unit keys, memories, flags */
int fw_host_key(const fw_host *h, int unit) { return h->dev.units[unit].key; }
int fw_host_unit_of(const fw_host *h, int id) { return fw_unit_of(&h->dev, (uint8_t)id); }
uint8_t *fw_host_mem(fw_host *h, int unit) { return h->dev.units[unit].mem; }
int fw_host_pending(const fw_host *h, int unit) { return h->dev.units[unit].pending; }
int fw_host_flags(const fw_host *h) { return h->dev.watchdog_flag | (h->dev.limit_reject_flag << 1); }
uint32_t fw_host_last_rx(const fw_host *h) { return h->dev.last_rx_ms; }
uint32_t fw_host_packets(const fw_host *h) { return h->dev.packets_handled; }
int fw_host_order(const fw_host *h, int k) { return h->dev.order[k]; }
/* keys of units 0..3 in bytes 0..3, the dict order (unit indices) in bytes 4..7: one call per lookup */
uint64_t fw_host_layout(const fw_host *h)
{
    uint64_t v = 0;
    for (int u = 0; u < FW_NUM_UNITS; u++)
        v |= (uint64_t)h->dev.units[u].key << (8 * u) | (uint64_t)h->dev.order[u] << (8 * (u + 4));
    return v;
}
uint16_t fw_host_status_word(const fw_host *h) { return fw_status_word(&h->dev); }
void fw_host_estop_input(fw_host *h) { fw_estop_input(&h->dev); }
int64_t fw_host_next_hb(const fw_host *h) { return h->dev.can.hb_armed ? (int64_t)h->dev.can.next_hb : -1; }
