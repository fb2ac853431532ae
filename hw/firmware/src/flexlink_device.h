/*
 * flexlink_device.h - the device side of FlexLink protocol v1 as a pure state machine.
 *
 * What a DAQ board runs between its UART and its control timer: it consumes received bytes
 * (fl_device_receive) and control ticks (fl_device_tick), keeps the session (streaming,
 * amplifier enable, latched faults, the 50 ms command watchdog) and returns the bytes to
 * transmit. After every call the board drives dev->output_nm to the amplifier and the enable
 * line from dev->enabled. No I/O, no clock of its own: time is the caller's now_us (uint32
 * microseconds, wrapping; elapsed times use the signed 32-bit difference).
 *
 * hw/device.py is the same logic in Python (the emulator runs it); both produce identical
 * bytes for the session vectors in hw/firmware/vectors/flexlink_v1.txt.
 */
#ifndef FLEXLINK_DEVICE_H
#define FLEXLINK_DEVICE_H

#include "flexlink_proto.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Inputs the board reports at each tick. */
enum fl_input_bits {
    FL_IN_ESTOP = 1u << 0,        /* emergency-stop input active */
    FL_IN_AMP_FAULT = 1u << 1,    /* amplifier fault input active */
    FL_IN_ADC_CLIPPED = 1u << 2,  /* a gauge channel sits on an ADC rail this tick */
    FL_IN_ENCODER_ERROR = 1u << 3 /* the quadrature decoder saw an impossible transition */
};

typedef struct {
    uint8_t n_gauges;
    float gauge_position_m[FL_MAX_GAUGES];       /* [m] from the clamp */
    float gauge_volts_per_strain[FL_MAX_GAUGES]; /* [V per unit strain] */
    float gauge_volts_per_code;                  /* [V/code] */
    uint32_t encoder_counts_per_rev;             /* [counts/rev] */
    float torque_limit_nm;                       /* [N m] commands are clamped to +-this */
    uint8_t n_rates;
    uint16_t rates_hz[FL_MAX_RATES];             /* [Hz] each divides 1 MHz */
    uint16_t default_rate_hz;
    uint32_t device_id;
    const char *name;                            /* ASCII, <= 31 chars */
    uint8_t flags;                               /* FL_CAPS_* */
} fl_device_config_t;

typedef struct {
    const fl_device_config_t *cfg;
    fl_decoder_t dec;
    uint16_t tx_seq;
    uint8_t streaming;
    uint8_t enabled;
    uint16_t rate_hz;
    uint16_t latched;      /* latched status bits (WATCHDOG_TRIPPED, DEVICE_FAULT, ENCODER) */
    uint8_t fault_code;
    float command_nm;
    float output_nm;       /* drive this to the amplifier after every call */
    uint16_t cmd_seq;
    uint32_t last_cmd_us;
    uint32_t rx_lost;
    uint8_t rx_expect_valid;
    uint16_t rx_expect;
    uint32_t errors_reported;
    uint8_t inputs;
    uint32_t watchdog_trips;
    uint32_t tx_overflows; /* frames that did not fit the caller's buffer */
    /* transmit sink of the current call */
    uint8_t *tx;
    size_t tx_cap;
    size_t tx_len;
    uint32_t now_us;
} fl_device_t;

/* Power-up state: not streaming, disabled, default rate, counters zero. */
void fl_device_init(fl_device_t *d, const fl_device_config_t *cfg);
/* Bytes received at now_us; replies are written to tx (returns their total length). */
size_t fl_device_receive(fl_device_t *d, const uint8_t *data, size_t n, uint32_t now_us,
                         uint8_t *tx, size_t tx_cap);
/* One sampling instant: faults, watchdog, output, then FAULT frames and the SAMPLE. */
size_t fl_device_tick(fl_device_t *d, uint32_t now_us, int32_t encoder_counts,
                      const int16_t *gauge_codes, uint8_t inputs, uint8_t *tx, size_t tx_cap);
uint16_t fl_device_status(const fl_device_t *d);
uint32_t fl_device_period_us(const fl_device_t *d);
int32_t fl_elapsed_us(uint32_t now_us, uint32_t then_us);

#ifdef __cplusplus
}
#endif

#endif /* FLEXLINK_DEVICE_H */
