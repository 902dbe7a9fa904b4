/**
 * @file carslam_e2e.h
 * @brief End-to-end protection of the carslam CAN protocol, version 1 (docs/protocol.md).
 *
 * Every frame except LIDAR_SEGMENT carries a 4-bit alive counter (+1 mod 16 per frame of
 * its identifier; bit 48 or 52: carslam_e2e_counter_bit() in carslam_e2e_ids.h, generated
 * from the DBC) and in byte 7
 * a CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF, not reflected; check 0x4B) over the
 * identifier as two little-endian bytes followed by data bytes 0..6.  The lidar trailer
 * carries a CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, not reflected, no xorout; check
 * 0x29B1) over all ranges of a revolution as little-endian uint16.
 *
 * Sender:   pack with the generated carslam_<msg>_pack(), then carslam_e2e_protect() sets the
 *           counter from the sender's per-identifier state and writes the CRC.
 * Receiver: carslam_e2e_check() with one struct carslam_e2e_rx per identifier.
 *
 * Plain C99, no allocation, no floating point; bitwise CRCs (9 bytes per frame, 720 per
 * revolution: a few microseconds on a Cortex-M4).
 */

#ifndef CARSLAM_E2E_H
#define CARSLAM_E2E_H

#ifdef __cplusplus
extern "C" {
#endif

#include <stddef.h>
#include <stdint.h>

#include "carslam_e2e_ids.h"

#define CARSLAM_CRC16_INIT 0xFFFFu

/** Results of carslam_e2e_check(). */
#define CARSLAM_E2E_OK 0         /**< accepted (counter skips reported in *skipped_p) */
#define CARSLAM_E2E_BAD_DLC 1    /**< DLC is not 8: drop */
#define CARSLAM_E2E_BAD_CRC 2    /**< CRC byte wrong: drop */
#define CARSLAM_E2E_REPEATED 3   /**< counter repeats the last accepted one: stale, drop */
#define CARSLAM_E2E_NOT_E2E (-1) /**< identifier has no E2E protection */

/** Receiver state of one identifier; zero-initialise (no frame seen yet). */
struct carslam_e2e_rx {
    uint8_t last_counter;
    uint8_t seen;
};

/** CRC-8/SAE-J1850 of len bytes. */
uint8_t carslam_crc8_sae_j1850(const uint8_t *data_p, size_t len);

/** The E2E CRC byte: CRC-8/SAE-J1850 over id (2 bytes LE) + data_p[0..6]. */
uint8_t carslam_e2e_crc(uint16_t frame_id, const uint8_t *data_p);

/** Continue a CRC-16/CCITT-FALSE over len more bytes (start with CARSLAM_CRC16_INIT). */
uint16_t carslam_crc16_ccitt_false_update(uint16_t crc, const uint8_t *data_p, size_t len);

/** Continue the trailer checksum with one range in mm (fed as 2 little-endian bytes). */
uint16_t carslam_crc16_update_range(uint16_t crc, uint16_t range_mm);

/** CRC-16/CCITT-FALSE of len bytes. */
uint16_t carslam_crc16_ccitt_false(const uint8_t *data_p, size_t len);

/**
 * Protect a packed 8-byte frame: write *counter_p into its counter bits, the CRC into
 * byte 7, then advance *counter_p (mod 16).  Returns 0, or CARSLAM_E2E_NOT_E2E (frame
 * untouched) for an identifier without E2E.
 */
int carslam_e2e_protect(uint16_t frame_id, uint8_t *data_p, uint8_t *counter_p);

/** The 4-bit counter of a packed frame, or CARSLAM_E2E_NOT_E2E. */
int carslam_e2e_counter(uint16_t frame_id, const uint8_t *data_p);

/**
 * Check one received frame of an E2E identifier.  On CARSLAM_E2E_OK, *skipped_p (if not
 * NULL) is the number of counter values skipped since the last accepted frame (0 normally;
 * frames lost or dropped for CRC/DLC in between).  The state only advances on OK.
 */
int carslam_e2e_check(struct carslam_e2e_rx *state_p,
                      uint16_t frame_id,
                      const uint8_t *data_p,
                      uint8_t dlc,
                      uint8_t *skipped_p);

#ifdef __cplusplus
}
#endif

#endif /* CARSLAM_E2E_H */
