/* Host benchmark of the firmware's worst cases (tools/bench_firmware.py builds and runs it).
 * Each max-size frame (length field up to 1024: 1028..1031 bytes on the wire) goes in as an MCU loop
 * takes it (mcu/main.c): one byte per pass, each pass fw_feed then fw_poll, and after the last byte
 * passes of fw_poll alone until the instruction is done. Every pass is timed; for each pass position the
 * median over the repetitions is taken, and the largest of these medians is the frame's worst call
 * (a median per position, so one preemption of this process does not count as the firmware's time).
 * Prints: kind, bytes, worst call ns, its position, the last byte's pass ns, passes after the last
 * byte, mean pass ns, reply bytes. Not part of an MCU image. */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "fw.h"

static uint8_t sink_buf[1 << 20];
static size_t sink_n;
static void sink(void *ctx, const uint8_t *b, size_t n)
{
    (void)ctx;
    for (size_t k = 0; k < n && sink_n < sizeof sink_buf; k++)
        sink_buf[sink_n++] = b[k];
}

static double now_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec * 1e9 + (double)t.tv_nsec;
}

/* frame: header, id, length, body (already stuffed by the caller when it has to be), CRC */
static size_t frame(uint8_t *out, uint8_t id, const uint8_t *body, size_t n)
{
    size_t len = n + 2, m = 0;
    out[m++] = 0xFF, out[m++] = 0xFF, out[m++] = 0xFD, out[m++] = 0x00, out[m++] = id;
    out[m++] = (uint8_t)len, out[m++] = (uint8_t)(len >> 8);
    for (size_t k = 0; k < n; k++)
        out[m++] = body[k];
    uint16_t c = fw_crc16(0, out, m);
    out[m++] = (uint8_t)c, out[m++] = (uint8_t)(c >> 8);
    return m;
}

static int cmp(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

#define MAX_PASSES 4096

static void run(const char *kind, const uint8_t *wire, size_t n, int reps)
{
    static fw_device d;
    double *t = malloc(sizeof(double) * MAX_PASSES * (size_t)reps), col[4096];
    size_t passes = 0;
    fw_hal hal = {0};
    hal.uart_write = sink;
    for (int r = 0; r < reps; r++) {
        fw_init(&d, &hal, 0);
        sink_n = 0;
        size_t k = 0;
        for (; k < MAX_PASSES && (k < n || fw_busy(&d)); k++) {
            double t0 = now_ns();
            if (k < n)
                fw_feed(&d, wire + k, 1, 1);
            fw_poll(&d);
            t[(size_t)r * MAX_PASSES + k] = now_ns() - t0;
        }
        passes = k;
    }
    double worst = 0, last = 0, sum = 0;
    size_t at = 0;
    for (size_t k = 0; k < passes; k++) {
        for (int r = 0; r < reps; r++)
            col[r] = t[(size_t)r * MAX_PASSES + k];
        qsort(col, (size_t)reps, sizeof col[0], cmp);
        double med = col[reps / 2];
        sum += med;
        if (k + 1 == n)
            last = med;
        if (med > worst)
            worst = med, at = k;
    }
    printf("%s %zu %.0f %zu %.0f %zu %.1f %zu\n", kind, n, worst, at, last, passes - n, sum / (double)passes, sink_n);
    free(t);
}

int main(int argc, char **argv)
{
    int reps = argc > 1 ? atoi(argv[1]) : 200;
    if (reps < 1 || reps > 4096)
        reps = 200;
    static uint8_t body[1100], wire[1200];
    size_t n, m;

    /* the baseline: a PING of id 1 (10 bytes) */
    body[0] = FW_INS_PING;
    m = frame(wire, 1, body, 1);
    run("ping_baseline", wire, m, reps);

    /* SYNC WRITE of goal positions, 203 entries cycling ids 1, 2, 3 (each id: its last entry wins) */
    body[0] = FW_INS_SYNC_WRITE, body[1] = 116, body[2] = 0, body[3] = 4, body[4] = 0, n = 5;
    for (int k = 0; n + 5 <= 1022; k++) {
        body[n++] = (uint8_t)(1 + k % 3), body[n++] = 0x00, body[n++] = 0x08, body[n++] = 0, body[n++] = 0;
    }
    m = frame(wire, FW_BROADCAST_ID, body, n);
    run("sync_write_203", wire, m, reps);

    /* BULK WRITE, 170 one-byte writes of led to ids 1..3 */
    body[0] = FW_INS_BULK_WRITE, n = 1;
    for (int k = 0; n + 6 <= 1022; k++)
        body[n++] = (uint8_t)(1 + k % 3), body[n++] = 65, body[n++] = 0, body[n++] = 1, body[n++] = 0,
        body[n++] = (uint8_t)(k & 1);
    m = frame(wire, FW_BROADCAST_ID, body, n);
    run("bulk_write_170", wire, m, reps);

    /* SYNC READ of present_position from id 1, repeated 1017 times: 1017 status replies */
    body[0] = FW_INS_SYNC_READ, body[1] = 132, body[2] = 0, body[3] = 4, body[4] = 0, n = 5;
    while (n < 1022)
        body[n++] = 1;
    m = frame(wire, FW_BROADCAST_ID, body, n);
    run("sync_read_1017", wire, m, reps);

    /* BULK READ, 204 entries reading the whole table of ids 1..3 and the bridge: 204 status packets */
    body[0] = FW_INS_BULK_READ, n = 1;
    for (int k = 0; n + 5 <= 1022; k++) {
        uint8_t id = k % 4 == 3 ? 200 : (uint8_t)(1 + k % 4);
        body[n++] = id, body[n++] = 0, body[n++] = 0, body[n++] = id == 200 ? 192 : 148, body[n++] = 0;
    }
    m = frame(wire, FW_BROADCAST_ID, body, n);
    run("bulk_read_204", wire, m, reps);

    /* FAST SYNC READ of 16000 bytes from 4 units: one 64 KB packet, mostly filler past the tables */
    body[0] = FW_INS_FAST_SYNC_READ, body[1] = 0, body[2] = 0, body[3] = 0x80, body[4] = 0x3E, n = 5;
    body[n++] = 1, body[n++] = 2, body[n++] = 3, body[n++] = 200;
    m = frame(wire, FW_BROADCAST_ID, body, n);
    run("fast_sync_read_64k", wire, m, reps);

    /* WRITE of the servo's whole RAM area 64..147 of id 1 (37 fields checked, then ACCESS at a R field) */
    body[0] = FW_INS_WRITE, body[1] = 64, body[2] = 0, n = 3;
    for (int a = 64; a < 148; a++)
        body[n++] = 0;
    m = frame(wire, 1, body, n);
    run("write_84_bytes", wire, m, reps);

    /* a body of FF FF FD FD ...: the longest unstuffing (a WRITE that then fails its layout) */
    body[0] = FW_INS_WRITE, body[1] = 0, body[2] = 0, n = 3;
    while (n + 4 <= 1022)
        body[n++] = 0xFF, body[n++] = 0xFF, body[n++] = 0xFD, body[n++] = 0xFD;
    m = frame(wire, 1, body, n);
    run("stuffed_1019", wire, m, reps);

    /* a max-length candidate with a bad CRC: rejected, then every byte searched again */
    m = frame(wire, 1, body, 1022);
    wire[m - 1] ^= 0x55;
    run("bad_crc_1031", wire, m, reps);
    return 0;
}
