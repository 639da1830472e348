#ifndef UPRISE_RUNTIME_H
#define UPRISE_RUNTIME_H
#include <stdint.h>
#define RUNTIME_FAULT_MAGIC 0xFA17DEADu
extern volatile uint32_t runtime_fault_marker;
extern volatile uint32_t runtime_ticks_pending;
#endif
