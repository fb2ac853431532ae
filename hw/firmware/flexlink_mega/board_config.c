/*
 * board_config.c - the reference board's constants (see board_config.h).
 */
#include "board_config.h"

#include <string.h>

void fl_board_config(fl_device_config_t *cfg)
{
    /* Zeros of the 4th clamped-free mode's curvature on the 1 m beam (PHYSICS.md section 7). */
    static const float positions_m[3] = {0.094436f, 0.355912f, 0.641662f};
    /* Quarter bridge, gauge factor 2.1, 5 V excitation, gain 500: GF * Vex * G / 4 [V/strain]. */
    static const float volts_per_strain = 1312.5f;
    static const uint16_t rates_hz[4] = {250, 500, 1000, 2000};
    uint8_t j;

    memset(cfg, 0, sizeof *cfg);
    cfg->n_gauges = 3;
    for (j = 0; j < 3; j++) {
        cfg->gauge_position_m[j] = positions_m[j];
        cfg->gauge_volts_per_strain[j] = volts_per_strain;
    }
    cfg->gauge_volts_per_code = FL_BOARD_VOLTS_PER_CODE;
    cfg->encoder_counts_per_rev = 4096u; /* 1024-line encoder, x4 quadrature decoding */
    cfg->torque_limit_nm = FL_BOARD_TORQUE_LIMIT_NM;
    cfg->n_rates = 4;
    for (j = 0; j < 4; j++) {
        cfg->rates_hz[j] = rates_hz[j];
    }
    cfg->default_rate_hz = 1000;
    cfg->device_id = 1;
    cfg->name = "flexlink-mega v1";
    cfg->flags = 0;
}
