/* MSP430G2553 HAL and main loop: calibrated 16 MHz DCO, Timer_A0 CCR0 compare for the slots,
 * GPIO switch lines, USCI_A0 UART at 9600 baud (polled, so the slot ISR is the only interrupt and
 * its latency, hence the edge jitter, is bounded by one instruction), watchdog, info memory D. */
#include <msp430g2553.h>
#include <stdint.h>

#include "polo_core.h"
#include "polo_hal.h"

#define INFO_D ((volatile uint8_t *)0x1000u)
#define FLASH_DIV_40 (FN5 | FN2 | FN1 | FN0) /* 16 MHz / 40 = 400 kHz, inside 257-476 kHz */

static struct polo_fw fw;

/* Receive seam for mspdebug's simulator, which has no USCI model: the harness writes {1, byte} here
 * with `mw`. On hardware nothing writes it and it stays zero. */
volatile uint8_t polo_seam_rx[2];

static inline void interrupts_on(void)
{
    __asm__ volatile("eint\n\tnop");
}

static inline void interrupts_off(void)
{
    __asm__ volatile("dint\n\tnop");
}

void hal_lines_write(struct polo_fw *f, uint8_t p1, uint8_t p2)
{
    (void)f;
    P2OUT = p2;
    P1OUT = p1;
}

void hal_timer_start(struct polo_fw *f, uint16_t first_delay_ticks)
{
    (void)f;
    TA0CCTL0 = 0;
    TA0CTL = TASSEL_2 | MC_2 | TACLR; /* SMCLK = MCLK, continuous: compares are absolute times */
    TA0CCR0 = first_delay_ticks;
    TA0CCTL0 = CCIE;
}

void hal_timer_stop(struct polo_fw *f)
{
    (void)f;
    TA0CCTL0 = 0;
    TA0CTL = MC_0 | TACLR;
}

void hal_info_read(struct polo_fw *f, uint8_t *dst, uint8_t n)
{
    uint8_t i;

    (void)f;
    for (i = 0; i < n; i++) {
        dst[i] = INFO_D[i];
    }
}

static void flash_erase_d(void)
{
    FCTL2 = FWKEY | FSSEL_1 | FLASH_DIV_40;
    FCTL3 = FWKEY;
    FCTL1 = FWKEY | ERASE;
    INFO_D[0] = 0; /* dummy write starts the segment erase */
}

uint8_t hal_info_write(struct polo_fw *f, const uint8_t *src, uint8_t n)
{
    uint8_t i;
    uint8_t failed;

    (void)f;
    interrupts_off();
    flash_erase_d();
    FCTL1 = FWKEY | WRT;
    for (i = 0; i < n; i++) {
        INFO_D[i] = src[i];
    }
    FCTL1 = FWKEY;
    failed = (uint8_t)((FCTL3 & FAIL) != 0);
    FCTL3 = FWKEY | LOCK;
    interrupts_on();
    return failed;
}

void hal_info_erase(struct polo_fw *f)
{
    (void)f;
    interrupts_off();
    flash_erase_d();
    FCTL1 = FWKEY;
    FCTL3 = FWKEY | LOCK;
    interrupts_on();
}

__attribute__((interrupt(TIMER0_A0_VECTOR))) void slot_isr(void)
{
    /* Write first: the edge lands a fixed number of cycles after the compare. Then the next compare,
     * before the ~140-cycle computation of the edge after it. */
    P2OUT = fw.seq.next_p2;
    P1OUT = fw.seq.next_p1;
    TA0CCR0 += fw.seq.next_ticks;
    polo_seq_on_compare(&fw);
}

static void clock_init(void)
{
    /* An erased calibration (0xFF) would give a wrong DCO; keep the reset clock then (slots 16x
     * longer, visible on the FRAME pin) rather than guess. */
    if (CALBC1_16MHZ != 0xFFu) {
        DCOCTL = 0;
        BCSCTL1 = CALBC1_16MHZ;
        DCOCTL = CALDCO_16MHZ;
    }
    BCSCTL2 = 0;             /* MCLK = SMCLK = DCO */
    BCSCTL3 = LFXT1S_2;      /* ACLK = VLO (~12 kHz): the watchdog's clock, no crystal fitted */
}

static void ports_init(void)
{
    P2SEL = 0; /* P2.6/P2.7 are element lines, not XIN/XOUT */
    P2SEL2 = 0;
    P1OUT = 0;
    P2OUT = 0;
    P1DIR = POLO_P1_OUTPUT_MASK;
    P2DIR = POLO_P2_OUTPUT_MASK;
    P1SEL = POLO_P1_UART_MASK;
    P1SEL2 = POLO_P1_UART_MASK;
}

static void uart_init(void)
{
    UCA0CTL1 = UCSWRST | UCSSEL_2;
    UCA0BR0 = 104; /* 16 MHz / (16 * 104.17) = 9600 baud, oversampling (SLAU144 table 15-5) */
    UCA0BR1 = 0;
    UCA0MCTL = UCBRF_3 | UCOS16;
    UCA0CTL1 = UCSSEL_2;
}

int main(void)
{
    int16_t tx;

    WDTCTL = WDTPW | WDTHOLD;
    clock_init();
    ports_init();
    uart_init();
    polo_init(&fw);
    interrupts_on();
    for (;;) {
        /* ~2.7 s watchdog on the VLO: a stuck main loop resets the board. */
        WDTCTL = WDTPW | WDTCNTCL | WDTSSEL;
        if (IFG2 & UCA0RXIFG) {
            polo_rx_byte(&fw, UCA0RXBUF);
        }
        if (polo_seam_rx[0]) {
            polo_rx_byte(&fw, polo_seam_rx[1]);
            polo_seam_rx[0] = 0;
        }
        if (IFG2 & UCA0TXIFG) {
            tx = polo_tx_next(&fw);
            if (tx >= 0) {
                UCA0TXBUF = (uint8_t)tx;
            }
        }
        if (fw.reset_requested && fw.tx_len == 0 && !(UCA0STAT & UCBUSY)) {
            WDTCTL = 0; /* a wrong watchdog password forces a power-up clear */
        }
    }
}
