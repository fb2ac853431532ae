/*
 * flexlink_device.c - device-side protocol state machine (see flexlink_device.h and
 * hw/PROTOCOL.md section 5). Mirrors hw/device.py statement for statement.
 */
#include "flexlink_device.h"

#include <string.h>

#define DISABLING_INPUTS (FL_IN_ESTOP | FL_IN_AMP_FAULT | FL_IN_ENCODER_ERROR)

int32_t fl_elapsed_us(uint32_t now_us, uint32_t then_us)
{
    uint32_t d = now_us - then_us;
    if (d & 0x80000000ul) {
        return -(int32_t)(~d) - 1; /* two's complement without implementation-defined casts */
    }
    return (int32_t)d;
}

static uint16_t sat16(uint32_t x) { return x < 0xFFFFul ? (uint16_t)x : (uint16_t)0xFFFFu; }
static uint8_t sat8(uint32_t x) { return x < 0xFFul ? (uint8_t)x : (uint8_t)0xFFu; }

void fl_device_init(fl_device_t *d, const fl_device_config_t *cfg)
{
    memset(d, 0, sizeof *d);
    d->cfg = cfg;
    fl_decoder_init(&d->dec);
    d->rate_hz = cfg->default_rate_hz;
}

uint16_t fl_device_status(const fl_device_t *d)
{
    uint16_t s = d->latched;
    if (d->enabled) {
        s |= FL_ST_AMP_ENABLED;
    }
    return s;
}

uint32_t fl_device_period_us(const fl_device_t *d)
{
    return 1000000ul / d->rate_hz;
}

/* --- transmit --------------------------------------------------------------------------- */
static void emit(fl_device_t *d, uint8_t type, const uint8_t *payload, uint8_t len)
{
    size_t n = fl_encode_frame(d->tx + d->tx_len, d->tx_cap - d->tx_len, type, d->tx_seq,
                               payload, len);
    if (n == 0) {
        d->tx_overflows++;
        return;
    }
    d->tx_len += n;
    d->tx_seq = (uint16_t)(d->tx_seq + 1u);
}

static void emit_status(fl_device_t *d, uint16_t ack_seq)
{
    uint8_t p[16];
    fl_status_t m;
    m.status = fl_device_status(d);
    m.ack_seq = ack_seq;
    m.t_us = d->now_us;
    m.rx_crc_errors = sat16(d->dec.crc_errors);
    m.rx_framing_errors = sat16(d->dec.framing_errors);
    m.rx_lost = sat16(d->rx_lost);
    m.watchdog_trips = sat8(d->watchdog_trips);
    m.fault_code = d->fault_code;
    emit(d, FL_STATUS, p, (uint8_t)fl_pack_status(p, &m));
}

static void emit_caps(fl_device_t *d)
{
    uint8_t p[FL_MAX_PAYLOAD];
    fl_caps_t m;
    const fl_device_config_t *c = d->cfg;
    uint8_t j;
    size_t name_len = strlen(c->name);
    memset(&m, 0, sizeof m);
    m.protocol_version = FL_PROTOCOL_VERSION;
    m.n_gauges = c->n_gauges;
    m.rate_hz = d->rate_hz;
    m.encoder_counts_per_rev = c->encoder_counts_per_rev;
    m.torque_limit_nm = c->torque_limit_nm;
    m.gauge_volts_per_code = c->gauge_volts_per_code;
    m.watchdog_ms = (uint16_t)(FL_WATCHDOG_US / 1000u);
    m.n_rates = c->n_rates;
    m.flags = c->flags;
    for (j = 0; j < c->n_rates && j < FL_MAX_RATES; j++) {
        m.rates_hz[j] = c->rates_hz[j];
    }
    m.device_id = c->device_id;
    for (j = 0; j < c->n_gauges && j < FL_MAX_GAUGES; j++) {
        m.gauge_position_m[j] = c->gauge_position_m[j];
        m.gauge_volts_per_strain[j] = c->gauge_volts_per_strain[j];
    }
    m.name_len = (uint8_t)(name_len > FL_MAX_NAME ? FL_MAX_NAME : name_len);
    memcpy(m.name, c->name, m.name_len);
    emit(d, FL_CAPABILITIES, p, (uint8_t)fl_pack_caps(p, &m));
}

static void disable(fl_device_t *d)
{
    d->enabled = 0;
    d->command_nm = 0.0f;
    d->output_nm = 0.0f;
}

/* Host acknowledgement: clear latched faults whose cause is gone. */
static void clear_latches(fl_device_t *d, int encoder)
{
    uint16_t keep = 0;
    if (d->inputs & (FL_IN_ESTOP | FL_IN_AMP_FAULT)) {
        keep |= FL_ST_DEVICE_FAULT;
    }
    if (!encoder && (d->latched & FL_ST_ENCODER_FAULT)) {
        keep |= FL_ST_ENCODER_FAULT;
    }
    d->latched &= keep;
    if (!d->latched) {
        d->fault_code = FL_FAULT_NONE;
    }
}

static int rate_supported(const fl_device_config_t *c, uint16_t rate)
{
    uint8_t j;
    for (j = 0; j < c->n_rates; j++) {
        if (c->rates_hz[j] == rate) {
            return 1;
        }
    }
    return 0;
}

/* --- receive ---------------------------------------------------------------------------- */
static void on_frame(void *ctx, uint8_t type, uint16_t seq, const uint8_t *payload,
                     uint8_t len)
{
    fl_device_t *d = (fl_device_t *)ctx;
    if (type >= 0x80u) {
        return; /* a device->host type reaching the device: ignore */
    }
    if (type == FL_HELLO || !d->rx_expect_valid) {
        d->rx_expect = (uint16_t)(seq + 1u);
        d->rx_expect_valid = 1;
    } else {
        uint16_t gap = (uint16_t)(seq - d->rx_expect);
        if (gap < 0x8000u) {
            d->rx_lost += gap;
        }
        d->rx_expect = (uint16_t)(seq + 1u);
    }

    switch (type) {
    case FL_COMMAND: {
        fl_command_t m;
        float tau, lim;
        if (fl_unpack_command(payload, len, &m) != 0) {
            return;
        }
        tau = m.torque_nm;
        if (d->enabled && fl_f32_is_finite(tau)) {
            lim = d->cfg->torque_limit_nm;
            d->command_nm = tau > lim ? lim : (tau < -lim ? -lim : tau);
            d->cmd_seq = seq;
            d->last_cmd_us = d->now_us;
            d->output_nm = d->command_nm;
        }
        return;
    }
    case FL_HELLO: {
        fl_hello_t m;
        if (fl_unpack_hello(payload, len, &m) != 0) {
            return;
        }
        disable(d);
        clear_latches(d, 1);
        if (rate_supported(d->cfg, m.rate_hz)) {
            d->rate_hz = m.rate_hz;
        } else if (m.rate_hz == 0) {
            d->rate_hz = d->cfg->default_rate_hz;
        }
        d->cmd_seq = 0;
        d->streaming = 1;
        emit_caps(d);
        return;
    }
    case FL_ENABLE:
        clear_latches(d, 0);
        if (d->latched) {
            disable(d); /* a fault input is active (or an encoder fault): refuse */
        } else {
            d->enabled = 1;
            d->command_nm = 0.0f;
            d->output_nm = 0.0f;
            d->last_cmd_us = d->now_us;
        }
        emit_status(d, seq);
        return;
    case FL_DISABLE:
    case FL_CLOSE:
        disable(d);
        clear_latches(d, 0);
        if (type == FL_CLOSE) {
            d->streaming = 0;
        }
        emit_status(d, seq);
        return;
    case FL_GET_STATUS:
        emit_status(d, seq);
        return;
    default:
        return;
    }
}

size_t fl_device_receive(fl_device_t *d, const uint8_t *data, size_t n, uint32_t now_us,
                         uint8_t *tx, size_t tx_cap)
{
    d->tx = tx;
    d->tx_cap = tx_cap;
    d->tx_len = 0;
    d->now_us = now_us;
    fl_decoder_feed(&d->dec, data, n, on_frame, d);
    return d->tx_len;
}

/* --- the control tick ------------------------------------------------------------------- */
size_t fl_device_tick(fl_device_t *d, uint32_t now_us, int32_t encoder_counts,
                      const int16_t *gauge_codes, uint8_t inputs, uint8_t *tx, size_t tx_cap)
{
    static const uint8_t in_flag[3] = {FL_IN_ESTOP, FL_IN_AMP_FAULT, FL_IN_ENCODER_ERROR};
    static const uint8_t in_code[3] = {FL_FAULT_ESTOP, FL_FAULT_AMP, FL_FAULT_ENCODER};
    static const uint16_t in_bit[3] = {FL_ST_DEVICE_FAULT, FL_ST_DEVICE_FAULT,
                                       FL_ST_ENCODER_FAULT};
    uint8_t faults[4];
    uint8_t n_faults = 0;
    uint8_t rising, j;
    uint16_t status;
    uint32_t errors;

    d->tx = tx;
    d->tx_cap = tx_cap;
    d->tx_len = 0;
    d->now_us = now_us;
    inputs &= 0x0Fu;
    rising = (uint8_t)(inputs & (uint8_t)~d->inputs);
    d->inputs = inputs;
    for (j = 0; j < 3; j++) {
        if (inputs & in_flag[j]) {
            d->latched |= in_bit[j];
            if (rising & in_flag[j]) {
                d->fault_code = in_code[j];
                faults[n_faults++] = in_code[j];
            }
        }
    }
    if (inputs & DISABLING_INPUTS) {
        disable(d);
    }
    if (d->enabled && fl_elapsed_us(now_us, d->last_cmd_us) > (int32_t)FL_WATCHDOG_US) {
        disable(d);
        d->latched |= FL_ST_WATCHDOG_TRIPPED | FL_ST_DEVICE_FAULT;
        d->fault_code = FL_FAULT_WATCHDOG;
        d->watchdog_trips++;
        faults[n_faults++] = FL_FAULT_WATCHDOG;
    }
    d->output_nm = d->enabled ? d->command_nm : 0.0f;
    if (!d->streaming) {
        return 0;
    }
    status = fl_device_status(d);
    for (j = 0; j < n_faults; j++) {
        uint8_t p[8];
        fl_fault_t f;
        f.code = faults[j];
        f.status = status;
        f.t_us = now_us;
        emit(d, FL_FAULT, p, (uint8_t)fl_pack_fault(p, &f));
    }
    if (inputs & FL_IN_ADC_CLIPPED) {
        status |= FL_ST_ADC_CLIPPED;
    }
    errors = d->dec.crc_errors + d->dec.framing_errors;
    if (errors != d->errors_reported) {
        status |= FL_ST_COMM_ERROR;
        d->errors_reported = errors;
    }
    {
        uint8_t p[16 + 2 * FL_MAX_GAUGES];
        fl_sample_t s;
        s.t_us = now_us;
        s.encoder_counts = encoder_counts;
        s.status = status;
        s.cmd_seq = d->cmd_seq;
        s.torque_nm = d->output_nm;
        s.n_gauges = d->cfg->n_gauges;
        for (j = 0; j < s.n_gauges && j < FL_MAX_GAUGES; j++) {
            s.gauge[j] = gauge_codes[j];
        }
        emit(d, FL_SAMPLE, p, (uint8_t)fl_pack_sample(p, &s));
    }
    return d->tx_len;
}
