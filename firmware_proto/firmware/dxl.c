/* DYNAMIXEL Protocol 2.0 framing: CRC-16, byte stuffing and the streaming decoder.
 *
 * The decoder is firmware_proto/stream.py's, rule for rule (a candidate at every FF FF FD 00; on a bad
 * header or CRC drop one byte and search again; a second header inside a pending candidate ends it;
 * after a CRC-valid frame the search restarts 4 bytes before its end), so the C and Python devices
 * accept exactly the same frames from any byte stream. Bytes arrive in any chunking: a chunk is taken
 * in pieces that fit the fixed buffer (a pending candidate never exceeds 7 + FW_MAX_LENGTH bytes). */
#include "fw.h"

uint16_t fw_crc16(uint16_t crc, const uint8_t *data, size_t n)
{
    for (size_t i = 0; i < n; i++)
        crc = (uint16_t)((crc << 8) ^ fw_crc_table[((crc >> 8) ^ data[i]) & 0xFFu]);
    return crc;
}

/* first FF FF FD 00 lying wholly inside b[from, to), or -1 */
static int32_t find_header(const uint8_t *b, uint32_t from, uint32_t to)
{
    for (uint32_t i = from; i + 4 <= to; i++)
        if (b[i] == 0xFF && b[i + 1] == 0xFF && b[i + 2] == 0xFD && b[i + 3] == 0x00)
            return (int32_t)i;
    return -1;
}

static int valid_id(uint8_t id) { return id <= FW_MAX_ID || id == FW_BROADCAST_ID; }

static int has_ff_ff_fd(const uint8_t *b, uint32_t n)
{
    for (uint32_t i = 0; i + 3 <= n; i++)
        if (b[i] == 0xFF && b[i + 1] == 0xFF && b[i + 2] == 0xFD)
            return 1;
    return 0;
}

/* Unstuff raw into out; 0 unless stuffing raw's result gives raw back (stream.py's BAD_STUFFING). */
static uint32_t unstuff(const uint8_t *raw, uint32_t n, uint8_t *out)
{
    uint32_t m = 0, i = 0;
    while (i < n) {
        if (i + 4 <= n && raw[i] == 0xFF && raw[i + 1] == 0xFF && raw[i + 2] == 0xFD && raw[i + 3] == 0xFD) {
            out[m++] = 0xFF, out[m++] = 0xFF, out[m++] = 0xFD;
            i += 4;
        } else {
            out[m++] = raw[i++];
        }
    }
    uint32_t k = 0, j = 0;
    while (j < m) {
        if (j + 3 <= m && out[j] == 0xFF && out[j + 1] == 0xFF && out[j + 2] == 0xFD) {
            if (k + 4 > n || raw[k] != 0xFF || raw[k + 1] != 0xFF || raw[k + 2] != 0xFD || raw[k + 3] != 0xFD)
                return 0;
            k += 4, j += 3;
        } else {
            if (k >= n || raw[k] != out[j])
                return 0;
            k++, j++;
        }
    }
    return k == n ? m : 0;
}

/* One CRC-valid frame's body (still stuffed): a packet for the device, or dropped as stream.py drops it. */
static void take_frame(fw_device *d, uint8_t id, const uint8_t *raw, uint32_t n, int stuffed)
{
    const uint8_t *body = raw;
    uint32_t bn = n;
    if (stuffed) {
        bn = unstuff(raw, n, d->body);
        if (!bn)
            return; /* bad stuffing */
        body = d->body;
    }
    if (body[0] == FW_INS_STATUS && bn < 2)
        return; /* a status packet without its error byte: malformed */
    d->now_ms = d->feed_ms;
    if (body[0] == FW_INS_STATUS)
        return; /* another device's reply on a shared bus */
    d->last_rx_ms = d->feed_ms;
    d->packets_handled++;
    fw_handle_body(d, id, body, (uint16_t)bn);
}

/* Extend the running CRC of rx[0:] and the stuffing search of the body at rx[7:] up to `to`: each byte is
 * looked at once, as it arrives, so the byte that ends a frame does not pay for the whole frame. */
static void extend(fw_device *d, uint32_t to)
{
    if (d->rx_crc_n < to) {
        d->rx_crc = fw_crc16(d->rx_crc, d->rx + d->rx_crc_n, to - d->rx_crc_n);
        d->rx_crc_n = (uint16_t)to;
    }
    const uint8_t *b = d->rx;
    uint32_t p = d->rx_ff_n < 7 ? 7 : d->rx_ff_n;
    for (; p + 3 <= to; p++)
        if (b[p] == 0xFF && b[p + 1] == 0xFF && b[p + 2] == 0xFD)
            d->rx_stuffed = 1;
    d->rx_ff_n = (uint16_t)p;
}

void fw_decode(fw_device *d)
{
    uint8_t *buf = d->rx;
    uint32_t n = d->rx_n, pos = 0, scanned = d->rx_scanned;
    d->rx_scanned = 0;
    while (!d->job) { /* an instruction in progress keeps the rest of the buffer waiting */
        int32_t h = find_header(buf, pos, n);
        if (h < 0) {
            uint32_t keep = n >= 3 ? n - 3 : 0; /* a header may be split across chunks */
            pos = keep > pos ? keep : pos;
            break;
        }
        uint32_t i = (uint32_t)h;
        pos = i;
        if (n - i < 7)
            break;
        uint8_t id = buf[i + 4];
        uint32_t length = (uint32_t)buf[i + 5] | ((uint32_t)buf[i + 6] << 8);
        if (!valid_id(id) || length < 3 || length > FW_MAX_LENGTH) {
            pos = i + 1;
            continue;
        }
        uint32_t total = 7 + length;
        uint32_t lim = i + total - 1 < n ? i + total - 1 : n;
        uint32_t from = i + 1;
        if (i == 0 && scanned > 4 && scanned - 3 > from)
            from = scanned - 3; /* the same pending candidate: its older bytes held no header */
        int32_t j = find_header(buf, from, lim);
        if (j >= 0) { /* interrupted by a new header */
            pos = (uint32_t)j;
            continue;
        }
        if (i == 0)
            extend(d, n < total - 2 ? n : total - 2);
        if (n - i < total) {
            d->rx_scanned = (uint16_t)(n - i);
            break;
        }
        uint32_t end = i + total;
        uint16_t want = (uint16_t)(buf[end - 2] | (buf[end - 1] << 8));
        /* a candidate further in (after a rejected one) has no running CRC: computed once, here */
        uint16_t crc = i == 0 ? d->rx_crc : fw_crc16(0, buf + i, total - 2);
        if (crc != want) {
            pos = i + 1;
            continue;
        }
        int stuffed = i == 0 ? d->rx_stuffed : has_ff_ff_fd(buf + i + 7, length - 2);
        take_frame(d, id, buf + i + 7, length - 2, stuffed);
        pos = end - 4; /* garbage that passed the CRC by chance cannot hide a frame overlapping its tail */
    }
    if (pos) {
        for (uint32_t k = pos; k < n; k++)
            buf[k - pos] = buf[k];
        n -= pos;
        d->rx_crc_n = 0, d->rx_crc = 0, d->rx_ff_n = 0, d->rx_stuffed = 0; /* rx[0] is another byte now */
    }
    d->rx_n = (uint16_t)n;
}

size_t fw_feed(fw_device *d, const uint8_t *data, size_t n, uint32_t now_ms)
{
    size_t taken = 0;
    d->feed_ms = now_ms;
    while (taken < n && d->rx_n < FW_RX_BUF) {
        size_t room = FW_RX_BUF - d->rx_n, left = n - taken;
        size_t take = left < room ? left : room;
        for (size_t k = 0; k < take; k++)
            d->rx[d->rx_n + k] = data[taken + k];
        d->rx_n = (uint16_t)(d->rx_n + take);
        taken += take;
        if (!d->job)
            fw_decode(d);
    }
    return taken;
}
