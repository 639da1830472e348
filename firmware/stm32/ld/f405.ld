/* STM32F405xG: 1 MiB flash, 112+16 KiB contiguous SRAM1/2 (RM0090 s.2.3; CCM not used). */
MEMORY
{
    FLASH (rx)  : ORIGIN = 0x08000000, LENGTH = 1024K
    RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 128K
}
STACK_SIZE = 2048;
INCLUDE sections.ld
