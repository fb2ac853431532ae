/*
 * flexlink_proto.c - FlexLink wire protocol v1 (see flexlink_proto.h and hw/PROTOCOL.md).
 */
#include "flexlink_proto.h"

#include <string.h>

typedef char fl_float_is_32_bits[(sizeof(float) == 4) ? 1 : -1];

/* --- little-endian helpers ------------------------------------------------------------ */
static void put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}

static void put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)((v >> 8) & 0xFFu);
    p[2] = (uint8_t)((v >> 16) & 0xFFu);
    p[3] = (uint8_t)(v >> 24);
}

static uint16_t get_u16(const uint8_t *p)
{
    return (uint16_t)(p[0] | ((uint16_t)p[1] << 8));
}

static uint32_t get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) |
           ((uint32_t)p[3] << 24);
}

uint32_t fl_f32_bits(float x)
{
    uint32_t bits;
    memcpy(&bits, &x, sizeof bits);
    return bits;
}

float fl_f32_from_bits(uint32_t bits)
{
    float x;
    memcpy(&x, &bits, sizeof x);
    return x;
}

int fl_f32_is_finite(float x)
{
    return (fl_f32_bits(x) & 0x7F800000ul) != 0x7F800000ul;
}

static void put_f32(uint8_t *p, float x) { put_u32(p, fl_f32_bits(x)); }
static float get_f32(const uint8_t *p) { return fl_f32_from_bits(get_u32(p)); }

/* --- CRC-16/CCITT-FALSE, bitwise (no table: 512 bytes of flash saved on the AVR) -------- */
uint16_t fl_crc16(uint16_t crc, const uint8_t *data, size_t n)
{
    size_t i;
    uint8_t bit;
    for (i = 0; i < n; i++) {
        crc ^= (uint16_t)((uint16_t)data[i] << 8);
        for (bit = 0; bit < 8; bit++) {
            if (crc & 0x8000u) {
                crc = (uint16_t)((crc << 1) ^ 0x1021u);
            } else {
                crc = (uint16_t)(crc << 1);
            }
        }
    }
    return crc;
}

int fl_length_ok(uint8_t type, uint8_t len)
{
    switch (type) {
    case FL_ENABLE:
    case FL_DISABLE:
    case FL_GET_STATUS:
    case FL_CLOSE:
        return len == 0;
    case FL_HELLO:
    case FL_COMMAND:
        return len == 4;
    case FL_SAMPLE:
        return len >= 18 && len <= 16 + 2 * FL_MAX_GAUGES && (len % 2) == 0;
    case FL_STATUS:
        return len == 16;
    case FL_FAULT:
        return len == 8;
    case FL_CAPABILITIES:
        return len >= FL_CAPS_FIXED + 8 && len <= FL_MAX_PAYLOAD;
    default:
        return 0;
    }
}

size_t fl_encode_frame(uint8_t *out, size_t cap, uint8_t type, uint16_t seq,
                       const uint8_t *payload, uint8_t len)
{
    size_t total = FL_HEADER_LEN + (size_t)len + FL_CRC_LEN;
    uint16_t crc;
    if (!fl_length_ok(type, len) || total > cap) {
        return 0;
    }
    out[0] = FL_SYNC0;
    out[1] = FL_SYNC1;
    out[2] = len;
    out[3] = type;
    put_u16(out + 4, seq);
    if (len) {
        memmove(out + FL_HEADER_LEN, payload, len);
    }
    crc = fl_crc16(0xFFFFu, out + 2, 4u + len);
    put_u16(out + FL_HEADER_LEN + len, crc);
    return total;
}

/* --- decoder ---------------------------------------------------------------------------- */
void fl_decoder_init(fl_decoder_t *d)
{
    memset(d, 0, sizeof *d);
}

static void drop(fl_decoder_t *d, uint16_t k)
{
    memmove(d->buf, d->buf + k, (size_t)(d->n - k));
    d->n = (uint16_t)(d->n - k);
}

static void process(fl_decoder_t *d, fl_frame_cb cb, void *ctx)
{
    for (;;) {
        uint16_t i = 0;
        uint8_t len, type;
        uint16_t total, crc, rx_crc;
        while (i < d->n) {
            if (d->buf[i] == FL_SYNC0 && (i + 1u == d->n || d->buf[i + 1] == FL_SYNC1)) {
                break;
            }
            i++;
        }
        if (i) {
            d->bytes_skipped += i;
            drop(d, i);
        }
        if (d->n < FL_HEADER_LEN) {
            return;
        }
        len = d->buf[2];
        type = d->buf[3];
        if (!fl_length_ok(type, len)) {
            d->framing_errors++;
            d->bytes_skipped++;
            drop(d, 1);
            continue;
        }
        total = (uint16_t)(FL_HEADER_LEN + len + FL_CRC_LEN);
        if (d->n < total) {
            return;
        }
        crc = fl_crc16(0xFFFFu, d->buf + 2, 4u + len);
        rx_crc = get_u16(d->buf + FL_HEADER_LEN + len);
        if (crc != rx_crc) {
            d->crc_errors++;
            d->bytes_skipped++;
            drop(d, 1);
            continue;
        }
        d->frames++;
        if (cb) {
            cb(ctx, type, get_u16(d->buf + 4), d->buf + FL_HEADER_LEN, len);
        }
        drop(d, total);
    }
}

void fl_decoder_feed(fl_decoder_t *d, const uint8_t *data, size_t n, fl_frame_cb cb, void *ctx)
{
    size_t k;
    for (k = 0; k < n; k++) {
        d->buf[d->n++] = data[k];
        process(d, cb, ctx);
    }
}

/* --- messages --------------------------------------------------------------------------- */
size_t fl_pack_hello(uint8_t *p, const fl_hello_t *m)
{
    p[0] = m->version;
    p[1] = m->flags;
    put_u16(p + 2, m->rate_hz);
    return 4;
}

int fl_unpack_hello(const uint8_t *p, uint8_t len, fl_hello_t *m)
{
    if (len != 4) {
        return -1;
    }
    m->version = p[0];
    m->flags = p[1];
    m->rate_hz = get_u16(p + 2);
    return 0;
}

size_t fl_pack_command(uint8_t *p, const fl_command_t *m)
{
    put_f32(p, m->torque_nm);
    return 4;
}

int fl_unpack_command(const uint8_t *p, uint8_t len, fl_command_t *m)
{
    if (len != 4) {
        return -1;
    }
    m->torque_nm = get_f32(p);
    return 0;
}

size_t fl_pack_sample(uint8_t *p, const fl_sample_t *m)
{
    uint8_t j;
    if (m->n_gauges < 1 || m->n_gauges > FL_MAX_GAUGES) {
        return 0;
    }
    put_u32(p, m->t_us);
    put_u32(p + 4, (uint32_t)m->encoder_counts);
    put_u16(p + 8, m->status);
    put_u16(p + 10, m->cmd_seq);
    put_f32(p + 12, m->torque_nm);
    for (j = 0; j < m->n_gauges; j++) {
        put_u16(p + 16 + 2 * j, (uint16_t)m->gauge[j]);
    }
    return 16u + 2u * m->n_gauges;
}

int fl_unpack_sample(const uint8_t *p, uint8_t len, fl_sample_t *m)
{
    uint8_t j, n;
    if (len < 18 || len > 16 + 2 * FL_MAX_GAUGES || (len % 2) != 0) {
        return -1;
    }
    n = (uint8_t)((len - 16) / 2);
    m->t_us = get_u32(p);
    m->encoder_counts = (int32_t)get_u32(p + 4);
    m->status = get_u16(p + 8);
    m->cmd_seq = get_u16(p + 10);
    m->torque_nm = get_f32(p + 12);
    m->n_gauges = n;
    for (j = 0; j < n; j++) {
        m->gauge[j] = (int16_t)get_u16(p + 16 + 2 * j);
    }
    return 0;
}

size_t fl_pack_status(uint8_t *p, const fl_status_t *m)
{
    put_u16(p, m->status);
    put_u16(p + 2, m->ack_seq);
    put_u32(p + 4, m->t_us);
    put_u16(p + 8, m->rx_crc_errors);
    put_u16(p + 10, m->rx_framing_errors);
    put_u16(p + 12, m->rx_lost);
    p[14] = m->watchdog_trips;
    p[15] = m->fault_code;
    return 16;
}

int fl_unpack_status(const uint8_t *p, uint8_t len, fl_status_t *m)
{
    if (len != 16) {
        return -1;
    }
    m->status = get_u16(p);
    m->ack_seq = get_u16(p + 2);
    m->t_us = get_u32(p + 4);
    m->rx_crc_errors = get_u16(p + 8);
    m->rx_framing_errors = get_u16(p + 10);
    m->rx_lost = get_u16(p + 12);
    m->watchdog_trips = p[14];
    m->fault_code = p[15];
    return 0;
}

size_t fl_pack_fault(uint8_t *p, const fl_fault_t *m)
{
    p[0] = m->code;
    p[1] = 0;
    put_u16(p + 2, m->status);
    put_u32(p + 4, m->t_us);
    return 8;
}

int fl_unpack_fault(const uint8_t *p, uint8_t len, fl_fault_t *m)
{
    if (len != 8) {
        return -1;
    }
    m->code = p[0];
    m->status = get_u16(p + 2);
    m->t_us = get_u32(p + 4);
    return 0;
}

size_t fl_pack_caps(uint8_t *p, const fl_caps_t *m)
{
    uint8_t j;
    size_t off;
    if (m->n_gauges < 1 || m->n_gauges > FL_MAX_GAUGES || m->n_rates < 1 ||
        m->n_rates > FL_MAX_RATES || m->name_len > FL_MAX_NAME) {
        return 0;
    }
    p[0] = m->protocol_version;
    p[1] = m->n_gauges;
    put_u16(p + 2, m->rate_hz);
    put_u32(p + 4, m->encoder_counts_per_rev);
    put_f32(p + 8, m->torque_limit_nm);
    put_f32(p + 12, m->gauge_volts_per_code);
    put_u16(p + 16, m->watchdog_ms);
    p[18] = m->n_rates;
    p[19] = m->flags;
    for (j = 0; j < FL_MAX_RATES; j++) {
        put_u16(p + 20 + 2 * j, j < m->n_rates ? m->rates_hz[j] : 0u);
    }
    put_u32(p + 36, m->device_id);
    off = 40;
    for (j = 0; j < m->n_gauges; j++) {
        put_f32(p + off, m->gauge_position_m[j]);
        put_f32(p + off + 4, m->gauge_volts_per_strain[j]);
        off += 8;
    }
    p[off++] = m->name_len;
    memcpy(p + off, m->name, m->name_len);
    return off + m->name_len;
}

int fl_unpack_caps(const uint8_t *p, uint8_t len, fl_caps_t *m)
{
    uint8_t j;
    size_t off;
    if (len < FL_CAPS_FIXED + 8) {
        return -1;
    }
    m->protocol_version = p[0];
    m->n_gauges = p[1];
    m->rate_hz = get_u16(p + 2);
    m->encoder_counts_per_rev = get_u32(p + 4);
    m->torque_limit_nm = get_f32(p + 8);
    m->gauge_volts_per_code = get_f32(p + 12);
    m->watchdog_ms = get_u16(p + 16);
    m->n_rates = p[18];
    m->flags = p[19];
    if (m->n_gauges < 1 || m->n_gauges > FL_MAX_GAUGES || m->n_rates < 1 ||
        m->n_rates > FL_MAX_RATES) {
        return -1;
    }
    if (40u + 8u * m->n_gauges + 1u > len) {
        return -1;
    }
    for (j = 0; j < FL_MAX_RATES; j++) {
        m->rates_hz[j] = get_u16(p + 20 + 2 * j);
    }
    m->device_id = get_u32(p + 36);
    off = 40;
    for (j = 0; j < m->n_gauges; j++) {
        m->gauge_position_m[j] = get_f32(p + off);
        m->gauge_volts_per_strain[j] = get_f32(p + off + 4);
        off += 8;
    }
    m->name_len = p[off];
    if (off + 1u + m->name_len != len) {
        return -1;
    }
    memcpy(m->name, p + off + 1, m->name_len);
    m->name[m->name_len] = '\0';
    return 0;
}
