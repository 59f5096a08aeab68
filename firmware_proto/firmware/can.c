/* CAN per cal_robot.dbc: firmware_proto/can_device.py's CanDeviceAdapter in C.
 *
 * Frames are packed and unpacked by cal_robot.c, generated from the DBC by `cantools
 * generate_c_source` (tests/test_firmware_build.py keeps it current). Host requests become
 * DYNAMIXEL instruction bodies handled by the same fw_handle_body the UART reaches, so the checks,
 * counters and latch are the serial side's; the adapter reads the first status reply through the
 * device's capture instead of parsing bytes. */
#include "cal_robot.h"
#include "fw.h"

#define BASE(id) ((uint16_t)((id) & (0x7FFu & ~(unsigned)FW_CAN_NODE_MASK)))

static void send(fw_device *d, uint16_t frame_id, const uint8_t *data, int n)
{
    if (n > 0 && d->hal.can_send)
        d->hal.can_send(d->hal.ctx, (uint16_t)(BASE(frame_id) | d->can.node), data, (uint8_t)n);
}

/* One request through the device (host activity for the watchdog); 1 if a status came back. */
static int transact(fw_device *d, uint8_t id, const uint8_t *body, uint16_t n, uint32_t now_ms)
{
    if (id > FW_MAX_ID && id != FW_BROADCAST_ID)
        return 0; /* no such id on the wire (device.py's encoder refuses it) */
    d->capture = 1, d->cap_got = 0;
    d->now_ms = d->last_rx_ms = now_ms;
    d->packets_handled++;
    fw_handle_body(d, id, body, n);
    while (fw_busy(d)) /* (a CAN request is one READ or WRITE: no job; but never leave one running) */
        fw_poll(d);
    d->capture = 0;
    return d->cap_got;
}

static void error_frame(fw_device *d, uint8_t kind, uint8_t servo, uint8_t bits, uint8_t seq)
{
    struct cal_robot_error_t m = {kind, servo, bits, seq};
    uint8_t b[8];
    send(d, CAL_ROBOT_ERROR_FRAME_ID, b, cal_robot_error_pack(b, &m, sizeof b));
}

static int16_t clamp16(int64_t v) { return (int16_t)(v < -32768 ? -32768 : v > 32767 ? 32767 : v); }

static void status_frame(fw_device *d, uint8_t seq)
{
    struct cal_robot_status_t m;
    cal_robot_status_init(&m);
    const uint8_t *sh = d->units[FW_ROLE_SHOULDER].mem, *el = d->units[FW_ROLE_ELBOW].mem,
                  *pen = d->units[FW_ROLE_PEN].mem;
    m.shoulder_pos = clamp16(fw_get(d, FW_ROLE_SHOULDER, FW_S_PRESENT_POSITION));
    m.elbow_pos = clamp16(fw_get(d, FW_ROLE_ELBOW, FW_S_PRESENT_POSITION));
    m.pen_pos = clamp16(fw_get(d, FW_ROLE_PEN, FW_S_PRESENT_POSITION));
    m.seq_echo = seq;
    m.shoulder_moving = sh[FW_S_MOVING] != 0;
    m.elbow_moving = el[FW_S_MOVING] != 0;
    m.pen_moving = pen[FW_S_MOVING] != 0;
    uint16_t word = fw_status_word(d);
    m.torque_on = (word & FW_SW_TORQUE_ON) != 0;
    m.estop_active = (word & FW_SW_ESTOP) != 0;
    uint8_t b[8];
    send(d, CAL_ROBOT_STATUS_FRAME_ID, b, cal_robot_status_pack(b, &m, sizeof b));
}

static uint8_t last_seq(const fw_device *d) { return d->can.last_seq < 0 ? 0 : (uint8_t)d->can.last_seq; }

static int write_reg(fw_device *d, uint8_t id, uint8_t addr_lo, uint8_t addr_hi, const uint8_t *data, int n,
                     uint32_t now)
{
    uint8_t body[3 + 4] = {FW_INS_WRITE, addr_lo, addr_hi};
    for (int k = 0; k < n; k++)
        body[3 + k] = data[k];
    return transact(d, id, body, (uint16_t)(3 + n), now) ? d->cap_err : -1;
}

static void ping_bridge(fw_device *d, uint32_t now)
{
    static const uint8_t body[1] = {FW_INS_PING};
    transact(d, d->units[FW_BRIDGE_UNIT].key, body, 1, now);
}

static void setpoint(fw_device *d, const int32_t goals[3], uint8_t seq, uint32_t now)
{
    if (d->can.last_seq >= 0 && seq != (uint8_t)(d->can.last_seq + 1))
        d->can.seq_gaps++;
    d->can.last_seq = seq;
    if (d->units[FW_BRIDGE_UNIT].mem[FW_B_ESTOP]) {
        ping_bridge(d, now); /* still host activity */
        error_frame(d, FW_CAN_KIND_ESTOP_ACTIVE, d->units[FW_BRIDGE_UNIT].key, FW_ERR_RESULT_FAIL, seq);
        status_frame(d, seq);
        return;
    }
    /* all or nothing: every goal within its servo's live limits before any is applied */
    for (int r = 0; r < 3; r++) {
        if (goals[r] < 0)
            continue;
        if (goals[r] < fw_get(d, r, FW_S_MIN_POSITION_LIMIT) || goals[r] > fw_get(d, r, FW_S_MAX_POSITION_LIMIT)) {
            uint8_t g[4] = {(uint8_t)goals[r], (uint8_t)(goals[r] >> 8), 0, 0};
            int err = write_reg(d, d->units[r].key, FW_S_GOAL_POSITION, 0, g, 4, now); /* its counters move */
            error_frame(d, FW_CAN_KIND_SETPOINT_REFUSED, d->units[r].key, (uint8_t)(err > 0 ? err : FW_ERR_DATA_LIMIT),
                        seq);
            return;
        }
    }
    for (int r = 0; r < 3; r++) {
        if (goals[r] < 0)
            continue;
        uint8_t g[4] = {(uint8_t)goals[r], (uint8_t)(goals[r] >> 8), 0, 0};
        int err = write_reg(d, d->units[r].key, FW_S_GOAL_POSITION, 0, g, 4, now);
        if (err < 0 || (err & 0x7F)) {
            error_frame(d, FW_CAN_KIND_SETPOINT_REFUSED, d->units[r].key, (uint8_t)(err > 0 ? err : FW_ERR_RESULT_FAIL),
                        seq);
            return;
        }
    }
    status_frame(d, seq);
}

static void reg_read(fw_device *d, const struct cal_robot_reg_read_req_t *q, uint32_t now)
{
    struct cal_robot_reg_read_resp_t m = {q->servo_id, q->address, q->size, FW_ERR_DATA_LENGTH, 0};
    uint8_t b[8];
    if (q->size >= 1 && q->size <= FW_CAN_REG_MAX_SIZE) {
        uint8_t body[5] = {FW_INS_READ, (uint8_t)q->address, (uint8_t)(q->address >> 8), q->size, 0};
        if (!transact(d, q->servo_id, body, 5, now))
            return;
        m.error = d->cap_err;
        m.value = 0;
        if (d->cap_len == q->size)
            for (int k = 0; k < q->size; k++)
                m.value |= (uint32_t)d->cap_data[k] << (8 * k);
    }
    send(d, CAL_ROBOT_REG_READ_RESP_FRAME_ID, b, cal_robot_reg_read_resp_pack(b, &m, sizeof b));
}

static void reg_write(fw_device *d, const struct cal_robot_reg_write_req_t *q, uint32_t now)
{
    struct cal_robot_reg_write_resp_t m = {q->servo_id, q->address, q->size, FW_ERR_DATA_LENGTH};
    uint8_t b[8];
    if (q->size >= 1 && q->size <= FW_CAN_REG_MAX_SIZE && (q->size == 4 || !(q->value >> (8 * q->size)))) {
        uint8_t v[4] = {(uint8_t)q->value, (uint8_t)(q->value >> 8), (uint8_t)(q->value >> 16),
                        (uint8_t)(q->value >> 24)};
        int err = write_reg(d, q->servo_id, (uint8_t)q->address, (uint8_t)(q->address >> 8), v, q->size, now);
        if (err < 0)
            return;
        m.error = (uint8_t)err;
    }
    send(d, CAL_ROBOT_REG_WRITE_RESP_FRAME_ID, b, cal_robot_reg_write_resp_pack(b, &m, sizeof b));
}

/* expected length of a host request by its node-1 frame id; 0: not a host request */
static int host_length(uint16_t base_node1)
{
    switch (base_node1) {
    case CAL_ROBOT_ESTOP_FRAME_ID: return CAL_ROBOT_ESTOP_LENGTH;
    case CAL_ROBOT_SETPOINT_FRAME_ID: return CAL_ROBOT_SETPOINT_LENGTH;
    case CAL_ROBOT_PEN_FRAME_ID: return CAL_ROBOT_PEN_LENGTH;
    case CAL_ROBOT_REG_READ_REQ_FRAME_ID: return CAL_ROBOT_REG_READ_REQ_LENGTH;
    case CAL_ROBOT_REG_WRITE_REQ_FRAME_ID: return CAL_ROBOT_REG_WRITE_REQ_LENGTH;
    case CAL_ROBOT_REBOOT_REQ_FRAME_ID: return CAL_ROBOT_REBOOT_REQ_LENGTH;
    case CAL_ROBOT_HOST_HEARTBEAT_FRAME_ID: return CAL_ROBOT_HOST_HEARTBEAT_LENGTH;
    default: return 0;
    }
}

void fw_can_init(fw_device *d, uint8_t node)
{
    fw_can *c = &d->can;
    for (uint32_t k = 0; k < sizeof c->last_hw; k++)
        c->last_hw[k] = 0;
    c->last_seq = -1, c->seq_gaps = 0, c->hb_counter = 0, c->hb_armed = 0, c->next_hb = 0, c->last_word = 0;
    c->node = node;
}

void fw_can_handle(fw_device *d, uint16_t id, const uint8_t *data, uint8_t dlc, uint32_t now)
{
    uint8_t node = (uint8_t)(id & FW_CAN_NODE_MASK);
    uint16_t base = (uint16_t)(BASE(id) | 1u); /* the DBC spells every id for node 1 */
    int want = host_length(base);
    if (!want)
        return; /* not a request (another arm's reply, or not ours at all) */
    if (dlc != want) {
        if (node == d->can.node)
            error_frame(d, FW_CAN_KIND_BAD_FRAME, 0, FW_ERR_DATA_LENGTH, 0);
        return;
    }
    if (!(node == d->can.node || (node == FW_CAN_BROADCAST_NODE && base == CAL_ROBOT_ESTOP_FRAME_ID)))
        return;
    switch (base) {
    case CAL_ROBOT_SETPOINT_FRAME_ID: {
        struct cal_robot_setpoint_t m;
        cal_robot_setpoint_unpack(&m, data, dlc);
        int32_t g[3] = {m.shoulder_goal, m.elbow_goal, m.pen_goal};
        setpoint(d, g, m.seq, now);
        return;
    }
    case CAL_ROBOT_PEN_FRAME_ID: {
        struct cal_robot_pen_t m;
        cal_robot_pen_unpack(&m, data, dlc);
        int32_t g[3] = {-1, -1, m.pen_goal};
        setpoint(d, g, m.seq, now);
        return;
    }
    case CAL_ROBOT_ESTOP_FRAME_ID: {
        struct cal_robot_estop_t m;
        cal_robot_estop_unpack(&m, data, dlc);
        uint8_t v = m.engage ? 1 : 0;
        write_reg(d, d->units[FW_BRIDGE_UNIT].key, FW_B_ESTOP, 0, &v, 1, now);
        status_frame(d, last_seq(d));
        return;
    }
    case CAL_ROBOT_REG_READ_REQ_FRAME_ID: {
        struct cal_robot_reg_read_req_t m;
        cal_robot_reg_read_req_unpack(&m, data, dlc);
        reg_read(d, &m, now);
        return;
    }
    case CAL_ROBOT_REG_WRITE_REQ_FRAME_ID: {
        struct cal_robot_reg_write_req_t m;
        cal_robot_reg_write_req_unpack(&m, data, dlc);
        reg_write(d, &m, now);
        return;
    }
    case CAL_ROBOT_REBOOT_REQ_FRAME_ID: {
        struct cal_robot_reboot_req_t m;
        cal_robot_reboot_req_unpack(&m, data, dlc);
        static const uint8_t body[1] = {FW_INS_REBOOT};
        if (transact(d, m.servo_id, body, 1, now)) {
            struct cal_robot_reboot_resp_t r = {m.servo_id, d->cap_err};
            uint8_t b[8];
            send(d, CAL_ROBOT_REBOOT_RESP_FRAME_ID, b, cal_robot_reboot_resp_pack(b, &r, sizeof b));
        }
        return;
    }
    default: /* HOST_HEARTBEAT: host activity for the watchdog */
        ping_bridge(d, now);
        return;
    }
}

static void heartbeat(fw_device *d)
{
    uint16_t word = fw_status_word(d);
    struct cal_robot_device_heartbeat_t m;
    cal_robot_device_heartbeat_init(&m);
    m.counter = d->can.hb_counter++;
    m.state = (word & FW_SW_ESTOP)       ? FW_CAN_STATE_ESTOP
              : (word & FW_SW_WATCHDOG)  ? FW_CAN_STATE_WATCHDOG
              : (word & FW_SW_TORQUE_ON) ? FW_CAN_STATE_ARMED
              : (word & FW_SW_READY)     ? FW_CAN_STATE_IDLE
                                         : FW_CAN_STATE_BOOT;
    m.status_word = word;
    m.seq_gaps = d->can.seq_gaps;
    int64_t t = fw_get(d, FW_BRIDGE_UNIT, FW_B_WATCHDOG_TIMEOUT);
    m.watchdog_timeout = (uint16_t)(t > 60000 ? 60000 : t);
    uint8_t b[8];
    send(d, CAL_ROBOT_DEVICE_HEARTBEAT_FRAME_ID, b, cal_robot_device_heartbeat_pack(b, &m, sizeof b));
}

void fw_can_poll(fw_device *d, uint32_t now)
{
    fw_can *c = &d->can;
    uint16_t word = fw_status_word(d);
    if ((word & FW_SW_WATCHDOG) && !(c->last_word & FW_SW_WATCHDOG))
        error_frame(d, FW_CAN_KIND_WATCHDOG, d->units[FW_BRIDGE_UNIT].key, 0, last_seq(d));
    c->last_word = word;
    for (int r = 0; r < 3; r++) {
        uint8_t sid = d->units[r].key, hw = d->units[r].mem[FW_S_HARDWARE_ERROR_STATUS];
        if (hw && hw != c->last_hw[sid])
            error_frame(d, FW_CAN_KIND_HARDWARE, sid, hw, last_seq(d));
        c->last_hw[sid] = hw;
    }
    if (!c->hb_armed || (int32_t)(now - c->next_hb) >= 0) {
        heartbeat(d);
        /* keep the cadence without drift, but never burst to catch up after a long gap */
        int late = !c->hb_armed || (int32_t)(now - c->next_hb) > FW_CAN_HEARTBEAT_MS;
        c->next_hb = (late ? now : c->next_hb) + FW_CAN_HEARTBEAT_MS;
        c->hb_armed = 1;
    }
}
