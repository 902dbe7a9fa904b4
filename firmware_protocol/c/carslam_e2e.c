/**
 * @file carslam_e2e.c
 * @brief CRC-8/SAE-J1850 and alive-counter E2E protection, CRC-16/CCITT-FALSE trailer
 *        checksum of the carslam CAN protocol (see carslam_e2e.h, docs/protocol.md).
 *
 * CRC parameters from the catalogue of parametrised CRC algorithms (R. Williams, "A
 * painless guide to CRC error detection algorithms", 1993): bitwise, MSB first.
 */

#include "carslam_e2e.h"

uint8_t carslam_crc8_sae_j1850(const uint8_t *data_p, size_t len)
{
    uint8_t crc = 0xFFu;
    size_t i;
    int bit;

    for (i = 0; i < len; i++) {
        crc ^= data_p[i];
        for (bit = 0; bit < 8; bit++) {
            crc = (crc & 0x80u) ? (uint8_t)((crc << 1) ^ 0x1Du) : (uint8_t)(crc << 1);
        }
    }

    return (uint8_t)(crc ^ 0xFFu);
}

uint8_t carslam_e2e_crc(uint16_t frame_id, const uint8_t *data_p)
{
    uint8_t buf[9];
    int i;

    buf[0] = (uint8_t)(frame_id & 0xFFu);
    buf[1] = (uint8_t)(frame_id >> 8);
    for (i = 0; i < 7; i++) {
        buf[2 + i] = data_p[i];
    }

    return carslam_crc8_sae_j1850(buf, sizeof(buf));
}

uint16_t carslam_crc16_ccitt_false_update(uint16_t crc, const uint8_t *data_p, size_t len)
{
    size_t i;
    int bit;

    for (i = 0; i < len; i++) {
        crc ^= (uint16_t)((uint16_t)data_p[i] << 8);
        for (bit = 0; bit < 8; bit++) {
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
        }
    }

    return crc;
}

uint16_t carslam_crc16_update_range(uint16_t crc, uint16_t range_mm)
{
    uint8_t le[2];

    le[0] = (uint8_t)(range_mm & 0xFFu);
    le[1] = (uint8_t)(range_mm >> 8);

    return carslam_crc16_ccitt_false_update(crc, le, 2);
}

uint16_t carslam_crc16_ccitt_false(const uint8_t *data_p, size_t len)
{
    return carslam_crc16_ccitt_false_update(CARSLAM_CRC16_INIT, data_p, len);
}

int carslam_e2e_counter(uint16_t frame_id, const uint8_t *data_p)
{
    int bit = carslam_e2e_counter_bit(frame_id);

    if (bit < 0) {
        return CARSLAM_E2E_NOT_E2E;
    }

    return (data_p[6] >> (bit - 48)) & 0x0F;
}

int carslam_e2e_protect(uint16_t frame_id, uint8_t *data_p, uint8_t *counter_p)
{
    int bit = carslam_e2e_counter_bit(frame_id);
    uint8_t shift;

    if (bit < 0) {
        return CARSLAM_E2E_NOT_E2E;
    }

    shift = (uint8_t)(bit - 48);
    data_p[6] = (uint8_t)((data_p[6] & ~(0x0Fu << shift)) | ((*counter_p & 0x0Fu) << shift));
    data_p[7] = carslam_e2e_crc(frame_id, data_p);
    *counter_p = (uint8_t)((*counter_p + 1u) & 0x0Fu);

    return 0;
}

int carslam_e2e_check(struct carslam_e2e_rx *state_p,
                      uint16_t frame_id,
                      const uint8_t *data_p,
                      uint8_t dlc,
                      uint8_t *skipped_p)
{
    int counter;
    uint8_t delta;

    if (skipped_p != NULL) {
        *skipped_p = 0;
    }
    if (carslam_e2e_counter_bit(frame_id) < 0) {
        return CARSLAM_E2E_NOT_E2E;
    }
    if (dlc != 8u) {
        return CARSLAM_E2E_BAD_DLC;
    }
    if (carslam_e2e_crc(frame_id, data_p) != data_p[7]) {
        return CARSLAM_E2E_BAD_CRC;
    }

    counter = carslam_e2e_counter(frame_id, data_p);
    if (state_p->seen) {
        delta = (uint8_t)((counter - state_p->last_counter) & 0x0F);
        if (delta == 0u) {
            return CARSLAM_E2E_REPEATED;
        }
        if (skipped_p != NULL) {
            *skipped_p = (uint8_t)(delta - 1u);
        }
    }
    state_p->last_counter = (uint8_t)counter;
    state_p->seen = 1u;

    return CARSLAM_E2E_OK;
}
