/*
 * flexlink_proto.h - FlexLink wire protocol v1: CRC, framing, decoder, message packing.
 *
 * Portable C99, no allocation, no I/O; shared by the Arduino firmware and the host test
 * harness. The normative spec is hw/PROTOCOL.md; hw/protocol.py is the same code in Python
 * and both are checked byte-for-byte against hw/firmware/vectors/flexlink_v1.txt.
 *
 * Frame (little-endian):  A5 5A | LEN | TYPE | SEQ(2) | PAYLOAD(LEN) | CRC(2)
 * CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0) over LEN..PAYLOAD.
 * Floats are IEEE-754 binary32.
 */
#ifndef FLEXLINK_PROTO_H
#define FLEXLINK_PROTO_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define FL_PROTOCOL_VERSION 1u
#define FL_SYNC0 0xA5u
#define FL_SYNC1 0x5Au
#define FL_HEADER_LEN 6u
#define FL_CRC_LEN 2u
#define FL_MAX_GAUGES 8u
#define FL_MAX_RATES 8u
#define FL_MAX_NAME 31u
#define FL_CAPS_FIXED 41u
#define FL_MAX_PAYLOAD (FL_CAPS_FIXED + 8u * FL_MAX_GAUGES + FL_MAX_NAME) /* 136 */
#define FL_MAX_FRAME (FL_HEADER_LEN + FL_MAX_PAYLOAD + FL_CRC_LEN)        /* 144 */
#define FL_WATCHDOG_US 50000ul

/* Frame types: host -> device below 0x80, device -> host from 0x80. */
enum fl_type {
    FL_HELLO = 0x01,
    FL_ENABLE = 0x02,
    FL_DISABLE = 0x03,
    FL_COMMAND = 0x04,
    FL_GET_STATUS = 0x05,
    FL_CLOSE = 0x06,
    FL_CAPABILITIES = 0x81,
    FL_SAMPLE = 0x82,
    FL_STATUS = 0x83,
    FL_FAULT = 0x84
};

/* Status bits (controlcore.signals.DeviceStatus). */
enum fl_status_bits {
    FL_ST_AMP_ENABLED = 1u << 0,
    FL_ST_WATCHDOG_TRIPPED = 1u << 1,
    FL_ST_ADC_CLIPPED = 1u << 2,
    FL_ST_ENCODER_FAULT = 1u << 3,
    FL_ST_STALE = 1u << 4,        /* host-side only */
    FL_ST_COMM_ERROR = 1u << 5,
    FL_ST_DEVICE_FAULT = 1u << 6,
    FL_ST_DISCONNECTED = 1u << 7  /* host-side only */
};

enum fl_fault_code {
    FL_FAULT_NONE = 0,
    FL_FAULT_WATCHDOG = 1,
    FL_FAULT_ESTOP = 2,
    FL_FAULT_AMP = 3,
    FL_FAULT_ENCODER = 4
};

#define FL_CAPS_EMULATED 0x01u

/* --- CRC and framing ------------------------------------------------------------------ */
uint16_t fl_crc16(uint16_t crc, const uint8_t *data, size_t n);
int fl_length_ok(uint8_t type, uint8_t len);
/* Writes one frame into out; returns its size, or 0 if it does not fit or LEN is invalid. */
size_t fl_encode_frame(uint8_t *out, size_t cap, uint8_t type, uint16_t seq,
                       const uint8_t *payload, uint8_t len);

/* --- incremental decoder (see PROTOCOL.md section 3) ------------------------------------ */
typedef void (*fl_frame_cb)(void *ctx, uint8_t type, uint16_t seq, const uint8_t *payload,
                            uint8_t len);

typedef struct {
    uint8_t buf[FL_MAX_FRAME];
    uint16_t n;
    uint32_t frames;
    uint32_t crc_errors;
    uint32_t framing_errors;
    uint32_t bytes_skipped;
} fl_decoder_t;

void fl_decoder_init(fl_decoder_t *d);
void fl_decoder_feed(fl_decoder_t *d, const uint8_t *data, size_t n, fl_frame_cb cb, void *ctx);

/* --- messages --------------------------------------------------------------------------- */
typedef struct {
    uint8_t version;
    uint8_t flags;
    uint16_t rate_hz;
} fl_hello_t;

typedef struct {
    float torque_nm;
} fl_command_t;

typedef struct {
    uint32_t t_us;
    int32_t encoder_counts;
    uint16_t status;
    uint16_t cmd_seq;
    float torque_nm;
    uint8_t n_gauges;
    int16_t gauge[FL_MAX_GAUGES];
} fl_sample_t;

typedef struct {
    uint16_t status;
    uint16_t ack_seq;
    uint32_t t_us;
    uint16_t rx_crc_errors;
    uint16_t rx_framing_errors;
    uint16_t rx_lost;
    uint8_t watchdog_trips;
    uint8_t fault_code;
} fl_status_t;

typedef struct {
    uint8_t code;
    uint16_t status;
    uint32_t t_us;
} fl_fault_t;

typedef struct {
    uint8_t protocol_version;
    uint8_t n_gauges;
    uint16_t rate_hz;
    uint32_t encoder_counts_per_rev;
    float torque_limit_nm;
    float gauge_volts_per_code;
    uint16_t watchdog_ms;
    uint8_t n_rates;
    uint8_t flags;
    uint16_t rates_hz[FL_MAX_RATES];
    uint32_t device_id;
    float gauge_position_m[FL_MAX_GAUGES];
    float gauge_volts_per_strain[FL_MAX_GAUGES];
    uint8_t name_len;
    char name[FL_MAX_NAME + 1];
} fl_caps_t;

/* pack: write the payload, return its length (0 if the message is invalid). */
size_t fl_pack_hello(uint8_t *p, const fl_hello_t *m);
size_t fl_pack_command(uint8_t *p, const fl_command_t *m);
size_t fl_pack_sample(uint8_t *p, const fl_sample_t *m);
size_t fl_pack_status(uint8_t *p, const fl_status_t *m);
size_t fl_pack_fault(uint8_t *p, const fl_fault_t *m);
size_t fl_pack_caps(uint8_t *p, const fl_caps_t *m);
/* unpack: return 0 on success, -1 for a payload that does not parse. */
int fl_unpack_hello(const uint8_t *p, uint8_t len, fl_hello_t *m);
int fl_unpack_command(const uint8_t *p, uint8_t len, fl_command_t *m);
int fl_unpack_sample(const uint8_t *p, uint8_t len, fl_sample_t *m);
int fl_unpack_status(const uint8_t *p, uint8_t len, fl_status_t *m);
int fl_unpack_fault(const uint8_t *p, uint8_t len, fl_fault_t *m);
int fl_unpack_caps(const uint8_t *p, uint8_t len, fl_caps_t *m);

/* float32 <-> bit pattern, and the finiteness test used for commands */
uint32_t fl_f32_bits(float x);
float fl_f32_from_bits(uint32_t bits);
int fl_f32_is_finite(float x);

#ifdef __cplusplus
}
#endif

#endif /* FLEXLINK_PROTO_H */
