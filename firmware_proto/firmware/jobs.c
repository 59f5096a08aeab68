/* The instructions whose work grows with their frame: SYNC READ (up to 1019 replies), BULK READ (204),
 * FAST SYNC READ (one packet of up to 64 KB) and BULK WRITE (204 writes). Each runs as a job: the call
 * that takes the frame's last byte only starts it, and every fw_poll does one bounded step (one status
 * packet, 256 bytes of a FAST SYNC READ, 8 writes, or 64 skipped entries), so no call ever handles a
 * whole max-size frame at once (tools/bench_firmware.py measures the worst call). Bytes that arrive
 * meanwhile wait in the receive buffer; the replies and the tables come out exactly as if the
 * instruction had run in one go, as device.py runs it. */
#include "fw_internal.h"

#define SKIP_STEP 64u  /* entries naming no unit of ours looked at per step */
#define WRITE_STEP 8u  /* BULK WRITE entries applied per step */
#define ZERO_STEP 256u /* FAST SYNC READ filler bytes per step */

enum { COLLECT, HEAD, DATA };

int fw_bulk_write_ok(const uint8_t *p, uint32_t pl)
{
    for (uint32_t k = 0; k < pl;) {
        if (pl - k < 5 || pl - k - 5 < fw_u16(p + k + 3))
            return 0;
        k += 5 + fw_u16(p + k + 3);
    }
    return 1;
}

void fw_job_start(fw_device *d, uint8_t ins, const uint8_t *p, uint32_t pl)
{
    for (uint32_t k = 0; k < pl; k++) /* p may be d->body + 1: copying forward is safe */
        d->body[k] = p[k];
    d->job = ins, d->job_pl = (uint16_t)pl, d->job_phase = COLLECT, d->job_cnt = 0, d->job_off = 0;
    d->job_k = ins == FW_INS_SYNC_READ || ins == FW_INS_FAST_SYNC_READ ? 4 : 0;
    d->job_addr = pl >= 4 ? fw_u16(p) : 0, d->job_len = pl >= 4 ? fw_u16(p + 2) : 0;
}

/* SYNC READ / BULK READ: the next entry naming one of our units answers; 1 when the list is done */
static int read_step(fw_device *d)
{
    const uint8_t *b = d->body;
    uint32_t step = d->job == FW_INS_SYNC_READ ? 1u : 5u;
    for (uint32_t budget = SKIP_STEP; d->job_k < d->job_pl && budget; budget--) {
        uint32_t k = d->job_k;
        d->job_k = (uint16_t)(k + step);
        int u = fw_unit_of(d, b[k]);
        if (u < 0)
            continue;
        if (step == 1)
            fw_read_reply(d, u, d->job_addr, d->job_len, 0);
        else
            fw_read_reply(d, u, fw_u16(b + k + 1), fw_u16(b + k + 3), 0);
        break;
    }
    return d->job_k >= d->job_pl;
}

static int bulk_write_step(fw_device *d)
{
    const uint8_t *b = d->body;
    for (uint32_t budget = WRITE_STEP; d->job_k < d->job_pl && budget; budget--) {
        uint32_t k = d->job_k;
        wr w = {b + k + 5, fw_u16(b + k + 1), fw_u16(b + k + 3)};
        d->job_k = (uint16_t)(k + 5 + w.n);
        int u = fw_unit_of(d, b[k]);
        if (u >= 0)
            fw_try_write(d, u, &w);
    }
    return d->job_k >= d->job_pl;
}

static void emit_crc(fw_device *d, const uint8_t *b, uint32_t n)
{
    d->job_crc = fw_crc16(d->job_crc, b, n);
    fw_emit(d, b, n);
}

/* FAST SYNC READ: one packet, a block per unit (error, id, data, then a CRC over the packet so far); not
 * stuffed. Phases: collect the units (each once, in request order), then per unit its head and data. */
static int fast_step(fw_device *d)
{
    uint32_t addr = d->job_addr, len = d->job_len;
    if (d->job_phase == COLLECT) {
        for (uint32_t budget = SKIP_STEP; d->job_k < d->job_pl && budget; budget--) {
            int u = fw_unit_of(d, d->body[d->job_k++]), seen = 0;
            for (int j = 0; j < d->job_cnt; j++)
                seen |= d->job_units[j] == u;
            if (u >= 0 && !seen)
                d->job_units[d->job_cnt++] = (uint8_t)u;
        }
        if (d->job_k < d->job_pl)
            return 0;
        uint32_t length = 1 + (uint32_t)d->job_cnt * (len + 4);
        if (!d->job_cnt || length > 0xFFFFu)
            return 1; /* the length field cannot say it (device.py raises here): no reply */
        uint8_t hdr[8] = {0xFF, 0xFF, 0xFD, 0x00, FW_BROADCAST_ID, (uint8_t)length, (uint8_t)(length >> 8),
                          FW_INS_STATUS};
        d->job_crc = 0;
        emit_crc(d, hdr, 8);
        d->job_phase = HEAD, d->job_k = 0;
        return 0;
    }
    int u = d->job_units[d->job_k];
    int ok = addr + len <= fw_table_size[u];
    if (d->job_phase == HEAD) {
        uint8_t head[2] = {fw_error_byte(d, u, ok ? FW_ERR_NONE : FW_ERR_ACCESS), d->units[u].key};
        emit_crc(d, head, 2);
        d->job_phase = DATA, d->job_off = 0;
        if (ok) { /* within the table: at most its 192 bytes */
            fw_read_bytes(d, u, addr, len);
            emit_crc(d, d->units[u].mem + addr, len);
            d->job_off = (uint16_t)len;
        }
        return 0;
    }
    static const uint8_t zeros[ZERO_STEP];
    if (d->job_off < len) { /* beyond the table: zeros, a bounded piece per step */
        uint32_t step = len - d->job_off < ZERO_STEP ? len - d->job_off : ZERO_STEP;
        emit_crc(d, zeros, step);
        d->job_off = (uint16_t)(d->job_off + step);
        return 0;
    }
    uint8_t c[2] = {(uint8_t)d->job_crc, (uint8_t)(d->job_crc >> 8)};
    emit_crc(d, c, 2);
    d->job_phase = HEAD;
    return ++d->job_k >= d->job_cnt;
}

void fw_poll(fw_device *d)
{
    if (!d->job)
        return;
    int done = d->job == FW_INS_BULK_WRITE ? bulk_write_step(d)
             : d->job == FW_INS_FAST_SYNC_READ ? fast_step(d)
                                                : read_step(d);
    if (!done)
        return;
    d->job = 0;
    fw_after_packet(d);
    fw_decode(d); /* the bytes that waited */
}
