/*
 * flexlink_mega.ino - FlexLink DAQ reference firmware for an Arduino Mega 2560 (protocol v1).
 *
 * The protocol logic (framing, CRC, HELLO/ENABLE/COMMAND handling, the 50 ms command watchdog,
 * latched faults) is the portable core in ../src (flexlink_device.c), the same code the host
 * harness checks against the test vectors. This file is only the board: pins, timers, ISRs.
 *
 * Wiring (Mega 2560):
 *   pin 2  (PE4, INT4)  encoder channel A      pin 3  (PE5, INT5)  encoder channel B
 *   A0, A1, A2          gauge bridge amplifiers 0..2, biased at 2.5 V (AVcc = 5 V reference)
 *   pin 11 (PB5, OC1A)  amplifier PWM, 20 kHz, duty = |torque| / torque limit
 *   pin 12 (PB6)        amplifier direction (high = negative torque)
 *   pin 13 (PB7)        amplifier enable (high = enabled; also the on-board LED). Fit an
 *                       external pull-down: during reset every pin floats.
 *   pin 18 (PD3)        e-stop input, active low (internal pull-up)
 *   pin 19 (PD2)        amplifier fault input, active low (internal pull-up)
 * Serial: USB (Serial, UART0) at 1 000 000 baud, 8N1 (exact with U2X at 16 MHz).
 *
 * Timing: Timer3 in CTC mode raises the control tick at the session rate (250..2000 Hz); the
 * tick is served in loop(): encoder snapshot, three ADC conversions (~28 us each at prescaler
 * 32), fl_device_tick(), output update, SAMPLE queued to the UART if it fits (never blocks).
 * The AVR hardware watchdog (60 ms) resets the MCU if loop() ever stalls; the protocol
 * watchdog (no valid COMMAND for 50 ms -> output 0, amplifier disabled) lives in the core.
 */
#include <Arduino.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>
#include <util/atomic.h>

#include "board_config.h"
#include "flexlink_device.h"

static const uint16_t kPwmTop = 799;  // 16 MHz / (799 + 1) = 20 kHz
static const uint8_t kGaugePins[3] = {A0, A1, A2};

static fl_device_config_t g_config;
static fl_device_t g_dev;
static uint8_t g_tx[2 * FL_MAX_FRAME];
static uint16_t g_rate_hz = 0;

static volatile int32_t g_counts = 0;
static volatile uint8_t g_enc_state = 0;
static volatile uint8_t g_enc_error = 0;
static volatile uint8_t g_tick_pending = 0;
static volatile uint32_t g_tick_us = 0;
static volatile uint16_t g_tick_overruns = 0;
static uint16_t g_tx_dropped = 0;

// Clear a watchdog reset flag before anything else runs, or the WDT stays armed at 15 ms.
void early_wdt_off(void) __attribute__((naked, used, section(".init3")));
void early_wdt_off(void)
{
    MCUSR = 0;
    wdt_disable();
}

// --- quadrature decoder ---------------------------------------------------------------------
// index = previous (B,A) << 2 | current (B,A): +1 / -1 one step, 0 no change, 2 impossible.
static const int8_t kQuad[16] = {0, 1, -1, 2, -1, 0, 2, 1, 1, 2, 0, -1, 2, -1, 1, 0};

static inline void encoder_step(void)
{
    uint8_t ab = (uint8_t)((PINE >> 4) & 0x03u);  // bit0 = A (PE4), bit1 = B (PE5)
    int8_t d = kQuad[(uint8_t)(g_enc_state << 2) | ab];
    g_enc_state = ab;
    if (d == 2) {
        g_enc_error = 1;
    } else {
        g_counts += d;
    }
}

ISR(INT4_vect) { encoder_step(); }
ISR(INT5_vect, ISR_ALIASOF(INT4_vect));

// --- control tick ---------------------------------------------------------------------------
ISR(TIMER3_COMPA_vect)
{
    if (g_tick_pending) {
        g_tick_overruns++;  // loop() did not serve the previous tick in time
    }
    g_tick_us = micros();
    g_tick_pending = 1;
}

static void set_tick_rate(uint16_t rate_hz)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        TCCR3A = 0;
        TCCR3B = _BV(WGM32) | _BV(CS31);  // CTC on OCR3A, clk/8 = 2 MHz
        OCR3A = (uint16_t)(F_CPU / 8ul / rate_hz - 1ul);
        TCNT3 = 0;
        TIFR3 = _BV(OCF3A);
        TIMSK3 = _BV(OCIE3A);
    }
    g_rate_hz = rate_hz;
}

// --- amplifier output -----------------------------------------------------------------------
static void apply_output(void)
{
    float tau = g_dev.output_nm;
    float mag = tau < 0.0f ? -tau : tau;
    float duty_f = mag / FL_BOARD_TORQUE_LIMIT_NM * (float)kPwmTop + 0.5f;
    uint16_t duty = duty_f >= (float)kPwmTop ? kPwmTop : (uint16_t)duty_f;
    if (!g_dev.enabled) {
        OCR1A = 0;
        PORTB &= (uint8_t)~_BV(PB7);
        return;
    }
    if (tau < 0.0f) {
        PORTB |= _BV(PB6);
    } else {
        PORTB &= (uint8_t)~_BV(PB6);
    }
    OCR1A = duty;
    PORTB |= _BV(PB7);
}

// --- serial transmit: SAMPLEs are dropped rather than block; replies may wait ----------------
static void transmit(const uint8_t *buf, size_t n)
{
    size_t off = 0;
    while (off + FL_HEADER_LEN <= n) {
        size_t size = FL_HEADER_LEN + (size_t)buf[off + 2] + FL_CRC_LEN;
        bool is_sample = buf[off + 3] == FL_SAMPLE;
        if (!is_sample || (size_t)Serial.availableForWrite() >= size) {
            Serial.write(buf + off, size);
        } else {
            g_tx_dropped++;
        }
        off += size;
    }
}

static void serve_tick(void)
{
    uint32_t t_us;
    int32_t counts;
    uint8_t enc_error;
    int16_t codes[3];
    uint8_t inputs = 0;
    uint8_t j;
    size_t n;

    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        t_us = g_tick_us;
        g_tick_pending = 0;
        counts = g_counts;
        enc_error = g_enc_error;
        g_enc_error = 0;
    }
    for (j = 0; j < 3; j++) {
        int raw = analogRead(kGaugePins[j]);
        if (raw <= 0 || raw >= 1023) {
            inputs |= FL_IN_ADC_CLIPPED;
        }
        codes[j] = (int16_t)(raw - FL_BOARD_ADC_ZERO_CODE);
    }
    if (!(PIND & _BV(PD3))) {
        inputs |= FL_IN_ESTOP;
    }
    if (!(PIND & _BV(PD2))) {
        inputs |= FL_IN_AMP_FAULT;
    }
    if (enc_error) {
        inputs |= FL_IN_ENCODER_ERROR;
    }
    n = fl_device_tick(&g_dev, t_us, counts, codes, inputs, g_tx, sizeof g_tx);
    apply_output();
    transmit(g_tx, n);
}

void setup(void)
{
    // Outputs safe first: PWM low, direction low, amplifier disabled.
    DDRB |= _BV(PB5) | _BV(PB6) | _BV(PB7);
    PORTB &= (uint8_t)~(_BV(PB5) | _BV(PB6) | _BV(PB7));
    // Timer1: fast PWM, TOP = ICR1 (mode 14), non-inverting on OC1A, no prescaler.
    TCCR1A = _BV(COM1A1) | _BV(WGM11);
    TCCR1B = _BV(WGM13) | _BV(WGM12) | _BV(CS10);
    ICR1 = kPwmTop;
    OCR1A = 0;

    pinMode(18, INPUT_PULLUP);  // e-stop
    pinMode(19, INPUT_PULLUP);  // amplifier fault
    pinMode(2, INPUT_PULLUP);   // encoder A
    pinMode(3, INPUT_PULLUP);   // encoder B

    // ADC: AVcc reference, prescaler 32 (500 kHz ADC clock, ~28 us per conversion).
    analogReference(DEFAULT);
    ADCSRA = (uint8_t)((ADCSRA & ~0x07u) | _BV(ADPS2) | _BV(ADPS0));

    // Encoder interrupts on any edge of A and B.
    g_enc_state = (uint8_t)((PINE >> 4) & 0x03u);
    EICRB = (uint8_t)((EICRB & ~0x0Fu) | _BV(ISC40) | _BV(ISC50));
    EIFR = _BV(INTF4) | _BV(INTF5);
    EIMSK |= _BV(INT4) | _BV(INT5);

    fl_board_config(&g_config);
    fl_device_init(&g_dev, &g_config);
    Serial.begin(1000000);
    set_tick_rate(g_dev.rate_hz);
    wdt_enable(WDTO_60MS);
}

void loop(void)
{
    uint8_t rx[32];
    size_t n = 0;
    wdt_reset();
    while (n < sizeof rx && Serial.available() > 0) {
        rx[n++] = (uint8_t)Serial.read();
    }
    if (n) {
        size_t out = fl_device_receive(&g_dev, rx, n, micros(), g_tx, sizeof g_tx);
        apply_output();  // DISABLE, CLOSE and COMMAND act on receipt
        transmit(g_tx, out);
        if (g_dev.rate_hz != g_rate_hz) {
            set_tick_rate(g_dev.rate_hz);
        }
    }
    if (g_tick_pending) {
        serve_tick();
    }
}
