/*
 * board_config.h - what the reference board knows about itself (reported in CAPABILITIES).
 *
 * Portable C: compiled into the firmware and into the host harness, which checks these
 * constants against the `device` record of the test vectors (= hw.vectors._mega_config), so
 * the firmware, the vectors and the Python side describe one board.
 */
#ifndef FLEXLINK_BOARD_CONFIG_H
#define FLEXLINK_BOARD_CONFIG_H

#include "flexlink_device.h"

#ifdef __cplusplus
extern "C" {
#endif

#define FL_BOARD_TORQUE_LIMIT_NM 5.0f        /* [N m] amplifier full scale at 100 % PWM */
#define FL_BOARD_ADC_ZERO_CODE 512           /* bridge amplifiers are biased at mid-rail */
#define FL_BOARD_VOLTS_PER_CODE (5.0f / 1024.0f) /* [V/code] 10-bit ADC, AVcc = 5 V */

/* Fills *cfg with the board's constants (gauge positions, calibration, rates, name). */
void fl_board_config(fl_device_config_t *cfg);

#ifdef __cplusplus
}
#endif

#endif /* FLEXLINK_BOARD_CONFIG_H */
