/* The firmware loop of a board (GRBL style: one loop, no interrupts needed, nothing allocated).
 *
 * Each pass: one step of an instruction in progress (fw_poll), host UART bytes into fw_feed, CAN frames into fw_can_handle, the e-stop pin, the
 * watchdog, the CAN heartbeat, then the servo outputs. A servo's pulse follows only goals the
 * device accepted (fw_hal.servo_goal), so no out-of-limit goal ever reaches a pin; torque off = no
 * pulses. Where the board has a sensor link (QEMU + hil_sim: board_io_*), measured positions come
 * back in; without one the tables report the commanded position (hobby servos have no feedback).
 *
 * Sensor link frames (docs/firmware.md), both directions A5 <kind> <payload> <sum of payload & 0xFF>:
 *   firmware -> sim  'S' pulse_us[3] (u16 LE each, 0 = no pulses)             every change or 20 ms
 *   sim -> firmware  'M' role u8, present_position i32 LE, moving u8, hardware_error u8
 *   sim -> firmware  'U' camera_url, 64 bytes NUL padded (the bridge's camera_url field)
 */
#include "board.h"
#include "fw.h"

#define OUT_PERIOD_MS 20u

static fw_device dev;
static int32_t goal[3];
static uint8_t torque[3], out_dirty = 1;
static const int32_t lo_tick[3] = FW_JOINT_LO_TICKS, hi_tick[3] = FW_JOINT_HI_TICKS;

/* The joint's range over the servo's 500..2500 us (a servo whose travel is the joint's range). Goals
 * reach here only once accepted, so within the limits; the clamp is for a misbehaving table. */
static uint16_t pulse_us(int role)
{
    if (!torque[role])
        return 0;
    int32_t us = 500 + ((goal[role] - lo_tick[role]) * 2000) / (hi_tick[role] - lo_tick[role]);
    return (uint16_t)(us < 500 ? 500 : us > 2500 ? 2500 : us);
}

static int role_of(uint8_t id)
{
    int u = fw_unit_of(&dev, id);
    return u >= 0 && u < FW_BRIDGE_UNIT ? u : -1;
}

static void put_present(int role, int32_t ticks)
{
    uint8_t b[4] = {(uint8_t)ticks, (uint8_t)(ticks >> 8), (uint8_t)(ticks >> 16), (uint8_t)(ticks >> 24)};
    fw_set_internal(&dev, role, FW_S_PRESENT_POSITION, b, 4);
}

static void on_goal(void *ctx, uint8_t id, int32_t ticks)
{
    (void)ctx;
    int r = role_of(id);
    if (r < 0)
        return;
    goal[r] = ticks;
    out_dirty = 1;
    if (!board_has_feedback())
        put_present(r, ticks);
}

static void on_torque(void *ctx, uint8_t id, uint8_t on)
{
    (void)ctx;
    int r = role_of(id);
    if (r >= 0)
        torque[r] = on, out_dirty = 1;
}

static void uart_write(void *ctx, const uint8_t *b, size_t n) { (void)ctx, board_host_write(b, n); }
static void can_send(void *ctx, uint16_t id, const uint8_t *d, uint8_t n) { (void)ctx, board_can_send(id, d, n); }
static int load(void *ctx, uint8_t s, uint8_t *b, uint16_t n) { return (void)ctx, board_storage_read(s, b, n); }
static void save(void *ctx, uint8_t s, const uint8_t *b, uint16_t n) { (void)ctx, board_storage_write(s, b, n); }

/* the sensor link's receiver: fixed-size frames by kind, resynchronised on A5 */
#define URL_SIZE 64
static uint8_t io[3 + URL_SIZE], io_n;

static void io_byte(uint8_t b)
{
    if (io_n == 0 && b != 0xA5)
        return;
    io[io_n++] = b;
    uint8_t size = io_n < 2 ? 2 : io[1] == 'M' ? 10 : io[1] == 'U' ? 3 + URL_SIZE : 2;
    if (io_n < size)
        return;
    io_n = 0;
    if (size == 2)
        return; /* an unknown kind */
    uint8_t sum = 0;
    for (int k = 2; k < size - 1; k++)
        sum = (uint8_t)(sum + io[k]);
    if (sum != io[size - 1])
        return;
    if (io[1] == 'U') {
        fw_set_internal(&dev, FW_BRIDGE_UNIT, FW_B_CAMERA_URL, io + 2, URL_SIZE);
        return;
    }
    if (io[2] >= FW_BRIDGE_UNIT)
        return;
    int r = io[2];
    put_present(r, (int32_t)((uint32_t)io[3] | (uint32_t)io[4] << 8 | (uint32_t)io[5] << 16 | (uint32_t)io[6] << 24));
    fw_set_internal(&dev, r, FW_S_MOVING, &io[7], 1);
    fw_set_internal(&dev, r, FW_S_HARDWARE_ERROR_STATUS, &io[8], 1);
}

static void outputs(uint32_t now)
{
    static uint32_t last;
    if (!out_dirty && now - last < OUT_PERIOD_MS)
        return;
    uint8_t f[9] = {0xA5, 'S'};
    uint8_t sum = 0;
    for (int r = 0; r < 3; r++) {
        uint16_t us = pulse_us(r);
        board_servo_pulse((uint8_t)r, us);
        f[2 + 2 * r] = (uint8_t)us, f[3 + 2 * r] = (uint8_t)(us >> 8);
    }
    for (int k = 2; k < 8; k++)
        sum = (uint8_t)(sum + f[k]);
    f[8] = sum;
    board_io_write(f, sizeof f);
    out_dirty = 0, last = now;
}

int main(void)
{
    static const fw_hal hal = {uart_write, can_send, on_goal, on_torque, 0, 0, 0, 0, load, save, 0};
    board_init();
    fw_init(&dev, &hal, board_millis());
    for (int r = 0; r < 3; r++)
        goal[r] = (int32_t)fw_get(&dev, r, FW_S_GOAL_POSITION);
    static uint8_t chunk[64];
    static size_t chunk_n, chunk_off; /* host bytes read but not yet taken (an instruction in progress) */
    for (;;) {
        uint32_t now = board_millis();
        fw_poll(&dev); /* one bounded step of a SYNC READ / BULK READ / BULK WRITE in progress */
        if (chunk_off == chunk_n) {
            chunk_n = chunk_off = 0;
            for (int c; chunk_n < sizeof chunk && (c = board_host_getc()) >= 0;)
                chunk[chunk_n++] = (uint8_t)c;
        }
        size_t n = chunk_n - chunk_off;
        if (n)
            chunk_off += fw_feed(&dev, chunk + chunk_off, n, now);
        uint16_t id;
        uint8_t data[8], dlc;
        while (!fw_busy(&dev) && board_can_recv(&id, data, &dlc)) /* CAN waits for a UART job */
            fw_can_handle(&dev, id, data, dlc, now), n = 1;
        int busy = n > 0 || fw_busy(&dev);
        for (int c; (c = board_io_getc()) >= 0; busy = 1)
            io_byte((uint8_t)c);
        if (board_estop_pressed())
            fw_estop_input(&dev);
        fw_tick(&dev, now);
        fw_can_poll(&dev, now);
        outputs(now);
        if (!busy)
            board_idle();
    }
}
