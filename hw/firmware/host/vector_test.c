/*
 * vector_test.c - replays hw/firmware/vectors/flexlink_v1.txt against the portable C core
 * (flexlink_proto.c, flexlink_device.c), byte for byte. The Python driver replays the same
 * file (hw.vectors.check), so both implementations are held to one set of bytes.
 *
 *   vector_test <vectors.txt>     exit 0 and "OK <n> checks" when every record matches
 *
 * Record format: see hw/vectors.py. Built by hw/firmware/build.py with
 * gcc -std=c99 -Wall -Wextra -Werror -pedantic.
 */
#define _POSIX_C_SOURCE 200809L

#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "board_config.h"
#include "flexlink_device.h"
#include "flexlink_proto.h"

#define MAX_FIELDS 32
#define MAX_BYTES 4096

typedef struct {
    char *key[MAX_FIELDS];
    char *val[MAX_FIELDS];
    int n;
} fields_t;

static long g_line;
static const char *g_kind;

static void die(const char *what)
{
    fprintf(stderr, "vector line %ld (%s): %s\n", g_line, g_kind ? g_kind : "?", what);
    exit(1);
}

static const char *get(const fields_t *f, const char *key)
{
    int i;
    for (i = 0; i < f->n; i++) {
        if (strcmp(f->key[i], key) == 0) {
            return f->val[i];
        }
    }
    fprintf(stderr, "vector line %ld: missing field %s\n", g_line, key);
    exit(1);
}

static unsigned long get_u(const fields_t *f, const char *key)
{
    char *end;
    const char *s = get(f, key);
    unsigned long v;
    errno = 0;
    v = strtoul(s, &end, 0);
    if (errno || *end) {
        die("bad unsigned number");
    }
    return v;
}

static long get_i(const fields_t *f, const char *key)
{
    char *end;
    const char *s = get(f, key);
    long v;
    errno = 0;
    v = strtol(s, &end, 0);
    if (errno || *end) {
        die("bad number");
    }
    return v;
}

/* hex string ("-" = empty) -> bytes; returns the length */
static size_t hex_bytes(const char *s, uint8_t *out, size_t cap)
{
    size_t n = 0;
    if (strcmp(s, "-") == 0) {
        return 0;
    }
    while (s[0] && s[1]) {
        unsigned int b;
        if (n >= cap || sscanf(s, "%2x", &b) != 1) {
            die("bad hex");
        }
        out[n++] = (uint8_t)b;
        s += 2;
    }
    if (*s) {
        die("odd hex length");
    }
    return n;
}

/* comma-separated numbers ("-" = none) -> longs; returns the count */
static int num_list(const char *s, long *out, int cap)
{
    int n = 0;
    char buf[1024];
    char *tok, *save = NULL;
    if (strcmp(s, "-") == 0) {
        return 0;
    }
    if (strlen(s) >= sizeof buf) {
        die("list too long");
    }
    strcpy(buf, s);
    for (tok = strtok_r(buf, ",", &save); tok; tok = strtok_r(NULL, ",", &save)) {
        char *end;
        if (n >= cap) {
            die("list too long");
        }
        /* float bit patterns exceed LONG_MAX on 32-bit longs: parse as unsigned then cast */
        if (tok[0] == '0' && (tok[1] == 'x' || tok[1] == 'X')) {
            out[n++] = (long)strtoul(tok, &end, 16);
        } else {
            out[n++] = strtol(tok, &end, 10);
        }
        if (*end) {
            die("bad list element");
        }
    }
    return n;
}

static float bits_f(unsigned long bits) { return fl_f32_from_bits((uint32_t)bits); }

static void split(char *line, char **kind, fields_t *f)
{
    char *tok, *save = NULL;
    f->n = 0;
    *kind = strtok_r(line, " \t\r\n", &save);
    while ((tok = strtok_r(NULL, " \t\r\n", &save)) != NULL) {
        char *eq = strchr(tok, '=');
        if (!eq || f->n >= MAX_FIELDS) {
            die("bad field");
        }
        *eq = '\0';
        f->key[f->n] = tok;
        f->val[f->n] = eq + 1;
        f->n++;
    }
}

/* --- decoder helpers ---------------------------------------------------------------------- */
typedef struct {
    char text[MAX_BYTES * 3];
    size_t len;
    int frames;
} collect_t;

static void collect_cb(void *ctx, uint8_t type, uint16_t seq, const uint8_t *payload,
                       uint8_t len)
{
    collect_t *c = (collect_t *)ctx;
    uint8_t i;
    char *p = c->text + c->len;
    if (c->frames) {
        *p++ = ',';
    }
    p += sprintf(p, "%02x:%u:", type, seq);
    if (len == 0) {
        *p++ = '-';
    }
    for (i = 0; i < len; i++) {
        p += sprintf(p, "%02x", payload[i]);
    }
    *p = '\0';
    c->len = (size_t)(p - c->text);
    c->frames++;
}

typedef struct {
    int count;
    uint8_t type;
    uint16_t seq;
    uint8_t len;
    uint8_t payload[FL_MAX_PAYLOAD];
} one_frame_t;

static void one_cb(void *ctx, uint8_t type, uint16_t seq, const uint8_t *payload, uint8_t len)
{
    one_frame_t *o = (one_frame_t *)ctx;
    o->count++;
    o->type = type;
    o->seq = seq;
    o->len = len;
    memcpy(o->payload, payload, len);
}

/* Decode a byte string that must hold exactly one frame. */
static void decode_one(const uint8_t *bytes, size_t n, one_frame_t *o)
{
    fl_decoder_t d;
    memset(o, 0, sizeof *o);
    fl_decoder_init(&d);
    fl_decoder_feed(&d, bytes, n, one_cb, o);
    if (o->count != 1 || d.crc_errors || d.framing_errors || d.bytes_skipped || d.n) {
        die("frame does not decode cleanly");
    }
}

static void expect_frame(uint8_t type, uint16_t seq, const uint8_t *payload, size_t len,
                         const fields_t *f)
{
    uint8_t want[MAX_BYTES], got[FL_MAX_FRAME];
    size_t nw = hex_bytes(get(f, "bytes"), want, sizeof want);
    size_t ng = fl_encode_frame(got, sizeof got, type, seq, payload, (uint8_t)len);
    if (ng != nw || memcmp(got, want, nw) != 0) {
        die("packed bytes differ");
    }
}

/* --- message records ---------------------------------------------------------------------- */
static void check_message(const char *kind, const fields_t *f)
{
    uint8_t p[FL_MAX_PAYLOAD], bytes[MAX_BYTES];
    size_t n = 0, nb;
    uint16_t seq = (uint16_t)get_u(f, "seq");
    uint8_t type = 0;
    one_frame_t o;
    long list[FL_MAX_GAUGES * 2];
    int k, i;

    if (strcmp(kind, "hello") == 0) {
        fl_hello_t m, r;
        m.version = (uint8_t)get_u(f, "version");
        m.flags = (uint8_t)get_u(f, "flags");
        m.rate_hz = (uint16_t)get_u(f, "rate_hz");
        type = FL_HELLO;
        n = fl_pack_hello(p, &m);
        expect_frame(type, seq, p, n, f);
        nb = hex_bytes(get(f, "bytes"), bytes, sizeof bytes);
        decode_one(bytes, nb, &o);
        if (fl_unpack_hello(o.payload, o.len, &r) || r.version != m.version ||
            r.flags != m.flags || r.rate_hz != m.rate_hz) {
            die("parsed fields differ");
        }
    } else if (strcmp(kind, "command") == 0) {
        fl_command_t m, r;
        m.torque_nm = bits_f(get_u(f, "torque"));
        type = FL_COMMAND;
        n = fl_pack_command(p, &m);
        expect_frame(type, seq, p, n, f);
        nb = hex_bytes(get(f, "bytes"), bytes, sizeof bytes);
        decode_one(bytes, nb, &o);
        if (fl_unpack_command(o.payload, o.len, &r) ||
            fl_f32_bits(r.torque_nm) != fl_f32_bits(m.torque_nm)) {
            die("parsed fields differ");
        }
    } else if (strcmp(kind, "sample") == 0) {
        fl_sample_t m, r;
        memset(&m, 0, sizeof m);
        m.t_us = (uint32_t)get_u(f, "t_us");
        m.encoder_counts = (int32_t)get_i(f, "counts");
        m.status = (uint16_t)get_u(f, "status");
        m.cmd_seq = (uint16_t)get_u(f, "cmd_seq");
        m.torque_nm = bits_f(get_u(f, "torque"));
        k = num_list(get(f, "gauges"), list, FL_MAX_GAUGES);
        m.n_gauges = (uint8_t)k;
        for (i = 0; i < k; i++) {
            m.gauge[i] = (int16_t)list[i];
        }
        type = FL_SAMPLE;
        n = fl_pack_sample(p, &m);
        expect_frame(type, seq, p, n, f);
        nb = hex_bytes(get(f, "bytes"), bytes, sizeof bytes);
        decode_one(bytes, nb, &o);
        if (fl_unpack_sample(o.payload, o.len, &r) || r.t_us != m.t_us ||
            r.encoder_counts != m.encoder_counts || r.status != m.status ||
            r.cmd_seq != m.cmd_seq || fl_f32_bits(r.torque_nm) != fl_f32_bits(m.torque_nm) ||
            r.n_gauges != m.n_gauges || memcmp(r.gauge, m.gauge, sizeof m.gauge[0] * m.n_gauges)) {
            die("parsed fields differ");
        }
    } else if (strcmp(kind, "status") == 0) {
        fl_status_t m, r;
        m.status = (uint16_t)get_u(f, "status");
        m.ack_seq = (uint16_t)get_u(f, "ack_seq");
        m.t_us = (uint32_t)get_u(f, "t_us");
        m.rx_crc_errors = (uint16_t)get_u(f, "rx_crc");
        m.rx_framing_errors = (uint16_t)get_u(f, "rx_framing");
        m.rx_lost = (uint16_t)get_u(f, "rx_lost");
        m.watchdog_trips = (uint8_t)get_u(f, "wd_trips");
        m.fault_code = (uint8_t)get_u(f, "fault");
        type = FL_STATUS;
        n = fl_pack_status(p, &m);
        expect_frame(type, seq, p, n, f);
        nb = hex_bytes(get(f, "bytes"), bytes, sizeof bytes);
        decode_one(bytes, nb, &o);
        if (fl_unpack_status(o.payload, o.len, &r) || r.status != m.status ||
            r.ack_seq != m.ack_seq || r.t_us != m.t_us || r.rx_crc_errors != m.rx_crc_errors ||
            r.rx_framing_errors != m.rx_framing_errors || r.rx_lost != m.rx_lost ||
            r.watchdog_trips != m.watchdog_trips || r.fault_code != m.fault_code) {
            die("parsed fields differ");
        }
    } else if (strcmp(kind, "fault") == 0) {
        fl_fault_t m, r;
        m.code = (uint8_t)get_u(f, "code");
        m.status = (uint16_t)get_u(f, "status");
        m.t_us = (uint32_t)get_u(f, "t_us");
        type = FL_FAULT;
        n = fl_pack_fault(p, &m);
        expect_frame(type, seq, p, n, f);
        nb = hex_bytes(get(f, "bytes"), bytes, sizeof bytes);
        decode_one(bytes, nb, &o);
        if (fl_unpack_fault(o.payload, o.len, &r) || r.code != m.code || r.status != m.status ||
            r.t_us != m.t_us) {
            die("parsed fields differ");
        }
    } else if (strcmp(kind, "caps") == 0) {
        fl_caps_t m, r;
        uint8_t name[64];
        long pos[FL_MAX_GAUGES], vps[FL_MAX_GAUGES], rates[FL_MAX_RATES];
        int ng, nv, nr;
        memset(&m, 0, sizeof m);
        m.protocol_version = (uint8_t)get_u(f, "version");
        m.rate_hz = (uint16_t)get_u(f, "rate_hz");
        m.encoder_counts_per_rev = (uint32_t)get_u(f, "cpr");
        m.torque_limit_nm = bits_f(get_u(f, "torque_limit"));
        m.gauge_volts_per_code = bits_f(get_u(f, "vpc"));
        m.watchdog_ms = (uint16_t)get_u(f, "watchdog_ms");
        m.flags = (uint8_t)get_u(f, "flags");
        nr = num_list(get(f, "rates"), rates, FL_MAX_RATES);
        m.n_rates = (uint8_t)nr;
        for (i = 0; i < nr; i++) {
            m.rates_hz[i] = (uint16_t)rates[i];
        }
        m.device_id = (uint32_t)get_u(f, "device_id");
        ng = num_list(get(f, "pos"), pos, FL_MAX_GAUGES);
        nv = num_list(get(f, "vps"), vps, FL_MAX_GAUGES);
        if (ng != nv) {
            die("pos and vps lengths differ");
        }
        m.n_gauges = (uint8_t)ng;
        for (i = 0; i < ng; i++) {
            m.gauge_position_m[i] = bits_f((unsigned long)pos[i]);
            m.gauge_volts_per_strain[i] = bits_f((unsigned long)vps[i]);
        }
        m.name_len = (uint8_t)hex_bytes(get(f, "name"), name, FL_MAX_NAME);
        memcpy(m.name, name, m.name_len);
        type = FL_CAPABILITIES;
        n = fl_pack_caps(p, &m);
        if (n == 0) {
            die("caps did not pack");
        }
        expect_frame(type, seq, p, n, f);
        nb = hex_bytes(get(f, "bytes"), bytes, sizeof bytes);
        decode_one(bytes, nb, &o);
        if (fl_unpack_caps(o.payload, o.len, &r) || r.protocol_version != m.protocol_version ||
            r.n_gauges != m.n_gauges || r.rate_hz != m.rate_hz ||
            r.encoder_counts_per_rev != m.encoder_counts_per_rev ||
            fl_f32_bits(r.torque_limit_nm) != fl_f32_bits(m.torque_limit_nm) ||
            fl_f32_bits(r.gauge_volts_per_code) != fl_f32_bits(m.gauge_volts_per_code) ||
            r.watchdog_ms != m.watchdog_ms || r.n_rates != m.n_rates || r.flags != m.flags ||
            r.device_id != m.device_id || r.name_len != m.name_len ||
            memcmp(r.name, m.name, m.name_len) != 0) {
            die("parsed fields differ");
        }
        for (i = 0; i < m.n_rates; i++) {
            if (r.rates_hz[i] != m.rates_hz[i]) {
                die("parsed rates differ");
            }
        }
        for (i = 0; i < m.n_gauges; i++) {
            if (fl_f32_bits(r.gauge_position_m[i]) != fl_f32_bits(m.gauge_position_m[i]) ||
                fl_f32_bits(r.gauge_volts_per_strain[i]) !=
                    fl_f32_bits(m.gauge_volts_per_strain[i])) {
                die("parsed gauges differ");
            }
        }
    } else if (strcmp(kind, "empty") == 0) {
        type = (uint8_t)get_u(f, "type");
        expect_frame(type, seq, p, 0, f);
        nb = hex_bytes(get(f, "bytes"), bytes, sizeof bytes);
        decode_one(bytes, nb, &o);
        if (o.len != 0) {
            die("empty message has a payload");
        }
    }
    if (o.seq != seq || o.type != type) {
        die("decoded header differs");
    }
}

static void check_bad(const fields_t *f)
{
    uint8_t p[MAX_BYTES];
    size_t n = hex_bytes(get(f, "payload"), p, sizeof p);
    uint8_t type = (uint8_t)get_u(f, "type");
    int rc = 0;
    if (n > 255) {
        die("payload too long");
    }
    switch (type) {
    case FL_CAPABILITIES: {
        fl_caps_t m;
        rc = fl_unpack_caps(p, (uint8_t)n, &m);
        break;
    }
    case FL_SAMPLE: {
        fl_sample_t m;
        rc = fl_unpack_sample(p, (uint8_t)n, &m);
        break;
    }
    default:
        die("no bad-payload check for this type");
    }
    if (rc == 0) {
        die("a bad payload was accepted");
    }
}

static void check_decode(const fields_t *f)
{
    static uint8_t stream[MAX_BYTES];
    static collect_t c;
    size_t n = hex_bytes(get(f, "stream"), stream, sizeof stream);
    int pass;
    for (pass = 0; pass < 2; pass++) {
        fl_decoder_t d;
        const char *want = get(f, "got");
        memset(&c, 0, sizeof c);
        fl_decoder_init(&d);
        if (pass == 0) {
            fl_decoder_feed(&d, stream, n, collect_cb, &c);
        } else {
            size_t k = 0;
            while (k < n) { /* uneven chunks: 1, 2, 3, ... bytes */
                size_t step = (k % 7) + 1;
                if (k + step > n) {
                    step = n - k;
                }
                fl_decoder_feed(&d, stream + k, step, collect_cb, &c);
                k += step;
            }
        }
        if (c.frames == 0) {
            strcpy(c.text, "-");
        }
        if (strcmp(c.text, want) != 0) {
            fprintf(stderr, "  got  %s\n  want %s\n", c.text, want);
            die("decoded frames differ");
        }
        if ((unsigned long)c.frames != get_u(f, "frames") || d.frames != get_u(f, "frames") ||
            d.crc_errors != get_u(f, "crc_errors") ||
            d.framing_errors != get_u(f, "framing_errors") ||
            d.bytes_skipped != get_u(f, "bytes_skipped") || d.n != get_u(f, "pending")) {
            fprintf(stderr, "  crc %lu framing %lu skipped %lu pending %u (pass %d)\n",
                    (unsigned long)d.crc_errors, (unsigned long)d.framing_errors,
                    (unsigned long)d.bytes_skipped, d.n, pass);
            die("decoder counters differ");
        }
    }
}

/* --- device sessions ---------------------------------------------------------------------- */
static fl_device_config_t g_cfg;
static char g_name[FL_MAX_NAME + 1];
static fl_device_t g_dev;
static uint8_t g_out[MAX_BYTES];
static size_t g_out_len;

static void load_device(const fields_t *f)
{
    long pos[FL_MAX_GAUGES], vps[FL_MAX_GAUGES], rates[FL_MAX_RATES];
    int ng, nv, nr, i;
    uint8_t name[FL_MAX_NAME];
    size_t nn;
    memset(&g_cfg, 0, sizeof g_cfg);
    ng = num_list(get(f, "pos"), pos, FL_MAX_GAUGES);
    nv = num_list(get(f, "vps"), vps, FL_MAX_GAUGES);
    if (ng != nv || (unsigned long)ng != get_u(f, "n_gauges")) {
        die("gauge lists differ");
    }
    g_cfg.n_gauges = (uint8_t)ng;
    for (i = 0; i < ng; i++) {
        g_cfg.gauge_position_m[i] = bits_f((unsigned long)pos[i]);
        g_cfg.gauge_volts_per_strain[i] = bits_f((unsigned long)vps[i]);
    }
    g_cfg.gauge_volts_per_code = bits_f(get_u(f, "vpc"));
    g_cfg.encoder_counts_per_rev = (uint32_t)get_u(f, "cpr");
    g_cfg.torque_limit_nm = bits_f(get_u(f, "torque_limit"));
    nr = num_list(get(f, "rates"), rates, FL_MAX_RATES);
    g_cfg.n_rates = (uint8_t)nr;
    for (i = 0; i < nr; i++) {
        g_cfg.rates_hz[i] = (uint16_t)rates[i];
    }
    g_cfg.default_rate_hz = (uint16_t)get_u(f, "default_rate");
    g_cfg.device_id = (uint32_t)get_u(f, "device_id");
    nn = hex_bytes(get(f, "name"), name, sizeof name);
    memcpy(g_name, name, nn);
    g_name[nn] = '\0';
    g_cfg.name = g_name;
    g_cfg.flags = (uint8_t)get_u(f, "flags");
}

/* The firmware's own constants must describe the board of the vectors' device record. */
static void check_board_config(void)
{
    fl_device_config_t b;
    uint8_t j;
    fl_board_config(&b);
    if (b.n_gauges != g_cfg.n_gauges || b.n_rates != g_cfg.n_rates ||
        fl_f32_bits(b.gauge_volts_per_code) != fl_f32_bits(g_cfg.gauge_volts_per_code) ||
        b.encoder_counts_per_rev != g_cfg.encoder_counts_per_rev ||
        fl_f32_bits(b.torque_limit_nm) != fl_f32_bits(g_cfg.torque_limit_nm) ||
        b.default_rate_hz != g_cfg.default_rate_hz || b.device_id != g_cfg.device_id ||
        strcmp(b.name, g_cfg.name) != 0 || b.flags != g_cfg.flags) {
        die("board_config.c differs from the device record");
    }
    for (j = 0; j < b.n_gauges; j++) {
        if (fl_f32_bits(b.gauge_position_m[j]) != fl_f32_bits(g_cfg.gauge_position_m[j]) ||
            fl_f32_bits(b.gauge_volts_per_strain[j]) !=
                fl_f32_bits(g_cfg.gauge_volts_per_strain[j])) {
            die("board_config.c gauge constants differ from the device record");
        }
    }
    for (j = 0; j < b.n_rates; j++) {
        if (b.rates_hz[j] != g_cfg.rates_hz[j]) {
            die("board_config.c rates differ from the device record");
        }
    }
}

static void check_state(const fields_t *f)
{
    char why[256];
    if (fl_f32_bits(g_dev.output_nm) != (uint32_t)get_u(f, "output") ||
        g_dev.enabled != get_u(f, "enabled") || g_dev.streaming != get_u(f, "streaming") ||
        fl_device_status(&g_dev) != get_u(f, "status") || g_dev.rate_hz != get_u(f, "rate_hz") ||
        g_dev.fault_code != get_u(f, "fault") || g_dev.cmd_seq != get_u(f, "cmd_seq")) {
        sprintf(why,
                "device state differs: output=0x%08lx enabled=%u streaming=%u status=%u "
                "rate_hz=%u fault=%u cmd_seq=%u",
                (unsigned long)fl_f32_bits(g_dev.output_nm), g_dev.enabled, g_dev.streaming,
                fl_device_status(&g_dev), g_dev.rate_hz, g_dev.fault_code, g_dev.cmd_seq);
        die(why);
    }
}

int main(int argc, char **argv)
{
    FILE *fp;
    char *line = NULL;
    size_t cap = 0;
    ssize_t got;
    long checks = 0;
    int have_device = 0, in_session = 0;

    if (argc != 2) {
        fprintf(stderr, "usage: %s vectors.txt\n", argv[0]);
        return 2;
    }
    fp = fopen(argv[1], "r");
    if (!fp) {
        perror(argv[1]);
        return 2;
    }
    while ((got = getline(&line, &cap, fp)) != -1) {
        char *kind;
        fields_t f;
        g_line++;
        if (got <= 1 || line[0] == '#') {
            continue;
        }
        split(line, &kind, &f);
        if (!kind) {
            continue;
        }
        g_kind = kind;
        if (strcmp(kind, "crc") == 0) {
            uint8_t data[MAX_BYTES];
            size_t n = hex_bytes(get(&f, "data"), data, sizeof data);
            if (fl_crc16(0xFFFFu, data, n) != get_u(&f, "crc")) {
                die("CRC differs");
            }
        } else if (strcmp(kind, "frame") == 0) {
            uint8_t payload[MAX_BYTES], bytes[MAX_BYTES];
            size_t np = hex_bytes(get(&f, "payload"), payload, sizeof payload);
            size_t nb = hex_bytes(get(&f, "bytes"), bytes, sizeof bytes);
            one_frame_t o;
            uint8_t type = (uint8_t)get_u(&f, "type");
            uint16_t seq = (uint16_t)get_u(&f, "seq");
            expect_frame(type, seq, payload, np, &f);
            decode_one(bytes, nb, &o);
            if (o.type != type || o.seq != seq || o.len != np || memcmp(o.payload, payload, np)) {
                die("decoded frame differs");
            }
        } else if (!strcmp(kind, "hello") || !strcmp(kind, "command") ||
                   !strcmp(kind, "sample") || !strcmp(kind, "status") ||
                   !strcmp(kind, "fault") || !strcmp(kind, "caps") || !strcmp(kind, "empty")) {
            check_message(kind, &f);
        } else if (strcmp(kind, "bad") == 0) {
            check_bad(&f);
        } else if (strcmp(kind, "decode") == 0) {
            check_decode(&f);
        } else if (strcmp(kind, "device") == 0) {
            load_device(&f);
            check_board_config();
            have_device = 1;
        } else if (strcmp(kind, "session") == 0) {
            if (!have_device) {
                die("session before any device record");
            }
            fl_device_init(&g_dev, &g_cfg);
            in_session = 1;
        } else if (strcmp(kind, "rx") == 0) {
            uint8_t data[MAX_BYTES];
            size_t n = hex_bytes(get(&f, "data"), data, sizeof data);
            if (!in_session) {
                die("rx outside a session");
            }
            g_out_len = fl_device_receive(&g_dev, data, n, (uint32_t)get_u(&f, "t_us"), g_out,
                                          sizeof g_out);
        } else if (strcmp(kind, "tick") == 0) {
            long codes[FL_MAX_GAUGES];
            int16_t g[FL_MAX_GAUGES];
            int k = num_list(get(&f, "gauges"), codes, FL_MAX_GAUGES), i;
            if (!in_session) {
                die("tick outside a session");
            }
            for (i = 0; i < k; i++) {
                g[i] = (int16_t)codes[i];
            }
            g_out_len = fl_device_tick(&g_dev, (uint32_t)get_u(&f, "t_us"),
                                       (int32_t)get_i(&f, "counts"), g,
                                       (uint8_t)get_u(&f, "inputs"), g_out, sizeof g_out);
        } else if (strcmp(kind, "expect") == 0) {
            uint8_t want[MAX_BYTES];
            size_t n = hex_bytes(get(&f, "data"), want, sizeof want);
            if (n != g_out_len || memcmp(want, g_out, n) != 0) {
                size_t i;
                fprintf(stderr, "  device sent ");
                for (i = 0; i < g_out_len; i++) {
                    fprintf(stderr, "%02x", g_out[i]);
                }
                fprintf(stderr, "\n");
                die("device output differs");
            }
        } else if (strcmp(kind, "state") == 0) {
            check_state(&f);
        } else if (strcmp(kind, "end") == 0) {
            in_session = 0;
            continue;
        } else {
            die("unknown record");
        }
        checks++;
    }
    free(line);
    fclose(fp);
    printf("OK %ld checks\n", checks);
    return 0;
}
